//! decode(): random map shapes, values and decoder settings (the image refinements with a random
//! image) give segments or an error, never a panic, and the segments are finite (and, when
//! clipped, inside the image).
#![no_main]
use libfuzzer_sys::fuzz_target;
use tplsd_core::ndarray::{Array2, Array3};
use tplsd_core::{DecodeConfig, Maps, decode};

include!("bytes.rs");

fuzz_target!(|data: &[u8]| {
    let mut b = Bytes(data);
    let (h, w) = (b.u8() as usize % 40, b.u8() as usize % 40);
    let with_line = b.u8() % 2 == 0;
    let mut cfg = DecodeConfig::tplsd();
    cfg.alpha = b.value();
    cfg.logits = b.u8() % 2 == 0;
    cfg.nms_kernel = b.u8() as usize % 12;
    cfg.threshold = b.value();
    cfg.top_k = if b.u8() % 2 == 0 { None } else { Some(b.u8() as usize) };
    cfg.min_length = b.value();
    cfg.length_scale = if b.u8() % 3 == 0 { b.value() } else { 0.0 };
    cfg.dedupe = b.value().abs() % 8.0;
    cfg.refine.snap_px = if b.u8() % 3 == 0 { b.value() } else { 0.0 };
    cfg.refine.extend_min_line = if b.u8() % 3 == 0 { b.value() } else { 0.0 };
    cfg.refine.trim_min_line = if b.u8() % 3 == 0 { b.value() } else { 0.0 };
    cfg.refine.merge_px = if b.u8() % 3 == 0 { b.value() } else { 0.0 };
    cfg.refine.merge_weight = b.value();
    cfg.refine.align_px = if b.u8() % 3 == 0 { b.value() } else { 0.0 };
    cfg.scale = [b.value(), b.value()];
    cfg.clip = b.u8() % 2 == 0;
    cfg.canonical_order = b.u8() % 2 == 0;
    let root = Array2::from_shape_fn((h, w), |_| b.value());
    let disp = Array3::from_shape_fn((4, h, w), |_| b.value());
    let line = Array2::from_shape_fn((h, w), |_| b.value());
    let Ok(mut maps) = Maps::new(root.view(), disp.view(), with_line.then(|| line.view())) else { return };
    // read last, so that the corpus written before them keeps its meaning for the fields above
    cfg.refine.edge_px = if b.u8() % 3 == 0 { b.value() } else { 0.0 };
    cfg.refine.edge_extend_px = if b.u8() % 3 == 0 { b.value() } else { 0.0 };
    let (ih, iw) = (b.u8() as usize % 64, b.u8() as usize % 64);
    let image = Array2::from_shape_fn((ih, iw), |_| b.value());
    if b.u8() % 4 != 0
        && let Ok(m) = maps.clone().with_image(image.view())
    {
        maps = m; // an image with no pixels is an error, and the maps go on without one
    }
    let (bw, bh) = (w as f32 * cfg.scale[0], h as f32 * cfg.scale[1]);
    let inside = |x: f32, y: f32| (0.0..=bw).contains(&x) && (0.0..=bh).contains(&y);
    if let Ok(segs) = decode(&maps, &cfg) {
        for s in segs {
            assert!(s.start.is_finite() && s.end.is_finite() && s.score.is_finite(), "{s:?} from {cfg:?}");
            assert!(
                !cfg.clip || (inside(s.start.x, s.start.y) && inside(s.end.x, s.end.y)),
                "{s:?} outside {bw} x {bh} from {cfg:?}"
            );
        }
    }
});
