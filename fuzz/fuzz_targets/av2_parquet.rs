#![no_main]
//! Argoverse 2 `scenario_*.parquet`.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let src = bytes::Bytes::copy_from_slice(data);
    let _ = lanegcn::data::av2::parse_scenario_parquet(src, "fuzz.parquet");
});
