//! Plot metadata as a portal submits it, then the parameters it resolves to.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(meta) = tlscarbon::plot::PlotMeta::from_json(data) {
        let p = meta.resolved_params(None).expect("a plot that parsed resolves");
        assert!(p.check().is_ok());
    }
});
