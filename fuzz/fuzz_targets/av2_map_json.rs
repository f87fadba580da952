#![no_main]
//! Argoverse 2 `log_map_archive_*.json`, then the lane map built from it.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(map) = lanegcn::data::av2::parse_map_json(text, "fuzz.json", "fuzz") {
            let _ = map.lanes_in_bbox(0.0, 0.0, 100.0);
        }
    }
});
