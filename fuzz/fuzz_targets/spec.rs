//! ModelSpec JSON: any text parses to a spec that passes its own checks, or to an error.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use tplsd_core::ModelSpec;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(spec) = ModelSpec::from_json(text, Path::new("fuzz.json")) {
        let again = ModelSpec::from_json(&spec.to_json(), Path::new("fuzz.json")).expect("a parsed spec re-parses");
        assert_eq!(again.to_json(), spec.to_json());
    }
});
