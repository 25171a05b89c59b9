//! The LAS/LAZ reader on arbitrary bytes, with a point budget as a job has one.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = tlscarbon::io::lasio::read_from(std::io::Cursor::new(data.to_vec()), 0, 1_000_000, true);
});
