#![no_main]
//! Config files: TOML when the first byte is even, JSON otherwise (one corpus for both).
//! A config that validates must give a parameter set.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&sel, rest)) = data.split_first() else {
        return;
    };
    if let Ok(text) = std::str::from_utf8(rest) {
        if let Ok(cfg) = lanegcn::config::Config::from_text(text, sel % 2 == 1) {
            let _ = lanegcn::model::param_specs(&cfg.model);
            let _ = cfg.optim.lr_at(0.0);
        }
    }
});
