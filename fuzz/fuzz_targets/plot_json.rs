//! Plot metadata as a portal submits it, then the run plan it resolves to.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(meta) = tlscarbon::plot::PlotMeta::from_json(data) {
        let plan = tlscarbon::app::RunPlan::resolve(&meta, None, None).expect("a plot that parsed resolves");
        assert!(plan.params.check().is_ok());
    }
});
