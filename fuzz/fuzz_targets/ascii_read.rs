//! The ASCII `x y z` reader on arbitrary bytes.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = tlscarbon::io::ascii::read_from(std::io::Cursor::new(data), 0, 1_000_000);
});
