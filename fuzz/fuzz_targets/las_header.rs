//! The upload-time header check on arbitrary bytes: it must refuse or accept, never panic,
//! abort or reserve what a header declares.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = tlscarbon::io::lasio::inspect_reader(std::io::Cursor::new(data.to_vec()));
});
