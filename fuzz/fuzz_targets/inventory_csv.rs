//! Field inventories (CSV, any delimiter) as uploaded for validation.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(trees) = tlscarbon::io::tables::inventory(data) {
        for t in trees {
            assert!(t.x.is_finite() && t.y.is_finite());
            assert!(t.dbh_cm.is_none_or(|d| d > 0.0 && d <= 1500.0));
        }
    }
});
