#![no_main]
//! Argoverse 1 forecasting CSV: `parse_csv` must return Ok or an error, never panic.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = lanegcn::data::av1::parse_csv("fuzz.csv", text, 1);
    }
});
