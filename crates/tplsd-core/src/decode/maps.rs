//! The maps of one image, in the layouts models produce.

use ndarray::{ArrayView2, ArrayView3, ArrayViewD, Axis, Ix2, Ix3};

use crate::{Error, Result};

/// The maps of one image, as views of any layout: `root` and `line` are `(H, W)`,
/// `disp` is `(4, H, W)` with channels `(dx_start, dy_start, dx_end, dy_end)` in map pixels.
/// An NHWC displacement map `(H, W, 4)` becomes `(4, H, W)` without a copy through
/// `view.permuted_axes([2, 0, 1])`, or use [`Maps::from_dyn`].
#[derive(Clone, Debug)]
pub struct Maps<'a> {
    /// Root-point (center) map.
    pub root: ArrayView2<'a, f32>,
    /// Displacement map, channels first.
    pub disp: ArrayView3<'a, f32>,
    /// Optional line segmentation map, for PFM.
    pub line: Option<ArrayView2<'a, f32>>,
    /// Optional gray image `(H, W)` the maps were predicted from, at its own resolution, for
    /// [`Refine::edge_px`](super::Refine::edge_px) and
    /// [`Refine::edge_extend_px`](super::Refine::edge_extend_px); see [`Maps::with_image`].
    pub image: Option<ArrayView2<'a, f32>>,
}

impl<'a> Maps<'a> {
    /// Checks that the shapes agree.
    pub fn new(
        root: ArrayView2<'a, f32>,
        disp: ArrayView3<'a, f32>,
        line: Option<ArrayView2<'a, f32>>,
    ) -> Result<Self> {
        let (h, w) = root.dim();
        if disp.dim() != (4, h, w) {
            return Err(Error::Shape(format!(
                "displacement map has shape {:?}, expected (4, {h}, {w}) to match the root map",
                disp.shape()
            )));
        }
        if let Some(l) = &line
            && l.dim() != (h, w)
        {
            return Err(Error::Shape(format!(
                "line map has shape {:?}, expected ({h}, {w}) to match the root map",
                l.shape()
            )));
        }
        Ok(Maps { root, disp, line, image: None })
    }

    /// Accepts the layouts models produce: root and line as `(H, W)`, `(1, H, W)`, `(1, 1, H, W)`,
    /// `(H, W, 1)` or `(1, H, W, 1)`; displacement as `(4, H, W)` or `(H, W, 4)`, with or without a
    /// leading batch axis of size 1. No data is copied.
    pub fn from_dyn(
        root: ArrayViewD<'a, f32>,
        disp: ArrayViewD<'a, f32>,
        line: Option<ArrayViewD<'a, f32>>,
    ) -> Result<Self> {
        let root = squeeze_score_map(root, "root")?;
        let line = line.map(|l| squeeze_score_map(l, "line")).transpose()?;
        let (h, w) = root.dim();
        let mut d = disp;
        while d.ndim() > 3 && d.shape()[0] == 1 {
            d = d.index_axis_move(Axis(0), 0);
        }
        let shape = d.shape().to_vec();
        let disp = match shape.as_slice() {
            [4, a, b] if (*a, *b) == (h, w) => d.into_dimensionality::<Ix3>().expect("checked ndim"),
            [a, b, 4] if (*a, *b) == (h, w) => {
                d.into_dimensionality::<Ix3>().expect("checked ndim").permuted_axes([2, 0, 1])
            }
            _ => {
                return Err(Error::Shape(format!(
                    "displacement map has shape {shape:?}; expected (4, {h}, {w}) or ({h}, {w}, 4) to match the root map"
                )));
            }
        };
        Maps::new(root, disp, line)
    }

    /// These maps with the gray image they were predicted from (any intensity scale: the image
    /// refinements compare its derivatives with each other), in image pixels: the decoder's `scale`
    /// maps map points onto it. Pixel `(c, r)` is the value at the point `(c + 0.5, r + 0.5)`.
    /// An image with no pixels is an error. See [`crate::infer::gray`] for one from an
    /// `image::DynamicImage`.
    pub fn with_image(mut self, image: ArrayView2<'a, f32>) -> Result<Self> {
        if image.is_empty() {
            return Err(Error::Shape(format!("image has shape {:?}; it needs at least one pixel", image.shape())));
        }
        self.image = Some(image);
        Ok(self)
    }

    /// Map height and width.
    pub fn dim(&self) -> (usize, usize) {
        self.root.dim()
    }
}

fn squeeze_score_map<'a>(mut a: ArrayViewD<'a, f32>, name: &str) -> Result<ArrayView2<'a, f32>> {
    let original = a.shape().to_vec();
    while a.ndim() > 2 && a.shape()[0] == 1 {
        a = a.index_axis_move(Axis(0), 0);
    }
    if a.ndim() == 3 && a.shape()[2] == 1 {
        a = a.index_axis_move(Axis(2), 0);
    }
    a.into_dimensionality::<Ix2>().map_err(|_| {
        Error::Shape(format!(
            "{name} map has shape {original:?}; expected (H, W), (1, H, W), (1, 1, H, W) or (1, H, W, 1)"
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn from_dyn_reads_nhwc_without_copy() {
        let root = ndarray::Array4::<f32>::zeros((1, 5, 6, 1));
        let disp = ndarray::Array4::<f32>::zeros((1, 5, 6, 4));
        let m = Maps::from_dyn(root.view().into_dyn(), disp.view().into_dyn(), None).unwrap();
        assert_eq!(m.disp.dim(), (4, 5, 6));
        assert_eq!(m.disp.as_ptr(), disp.as_ptr());
    }
}
