//! The image path: random bytes through the decoder (with its pixel limit) and the
//! preprocessing of every spec preset give a tensor or an error, never a panic or an abort.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use tplsd_core::infer::{ModelSpec, decode_image, preprocess::to_tensor, set_max_image_pixels};

fuzz_target!(|data: &[u8]| {
    set_max_image_pixels(1 << 22); // keep a run's memory small; the limit itself is under test too
    if let Ok(img) = decode_image(data, Path::new("fuzz-input")) {
        let side = 1 + data.len() % 37;
        for spec in [ModelSpec::tplsd(), ModelSpec::mlsd(), ModelSpec::mobile()] {
            let t = to_tensor(&img, &spec, [side, 1 + side / 2]);
            assert!(t.iter().all(|v| v.is_finite()));
        }
    }
});
