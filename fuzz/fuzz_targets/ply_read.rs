//! The PLY reader (ASCII and binary) on arbitrary bytes.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = tlscarbon::io::ply::read_from(std::io::Cursor::new(data), data.len() as u64, 0, 1_000_000);
});
