#![no_main]
//! Argoverse 1 vector-map XML, then the lane map built from it (box table, query grid).
use lanegcn::data::map_av1::{parse_vector_map_xml, LaneMap};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(lanes) = parse_vector_map_xml(text, "fuzz.xml") {
            if let Ok(map) = LaneMap::from_lanes("PIT", lanes, "fuzz.xml") {
                let _ = map.lanes_in_bbox(0.0, 0.0, 100.0);
            }
        }
    }
});
