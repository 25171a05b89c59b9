//! Wood density tables (GWDD-style CSV) as uploaded for a plot.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(t) = tlscarbon::io::tables::wood_density_bytes(data, "fuzz") {
        if let Some((v, _, _)) = t.lookup("Pinus sylvestris", None) {
            assert!((0.05..=1.6).contains(&v));
        }
    }
});
