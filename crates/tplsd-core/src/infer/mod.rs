//! ONNX inference: a [`Detector`] loads a model through ONNX Runtime, preprocesses images in Rust,
//! runs the model and decodes its maps.
//!
//! ONNX Runtime is loaded at run time (the `ort` crate's `load-dynamic`), never downloaded: the
//! library is taken from [`init_runtime`], else from the `ORT_DYLIB_PATH` environment variable.
//! The `onnxruntime` Python wheel ships one (`site-packages/onnxruntime/capi/libonnxruntime.so.1.*`);
//! the tplsd Python package finds and passes it by itself.

pub mod preprocess;
pub mod spec;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Mutex, OnceLock};

use image::DynamicImage;
use ndarray::ArrayD;
use ort::session::Session;
use ort::session::builder::GraphOptimizationLevel;
use ort::value::Tensor;

pub use preprocess::gray;
pub use spec::{Color, Layout, ModelSpec, Normalize, Resize};

use crate::decode::{self, DecodeConfig, Maps};
use crate::{Error, Result, Segment};

static RUNTIME: OnceLock<std::result::Result<(PathBuf, ort::environment::Environment), String>> = OnceLock::new();

/// Loads the ONNX Runtime library once per process. `path = None` uses `ORT_DYLIB_PATH`.
/// Later calls return the first outcome; a different path after a successful load is an error.
pub fn init_runtime(path: Option<&Path>) -> Result<&'static Path> {
    let outcome = RUNTIME.get_or_init(|| {
        let path = match path.map(Path::to_path_buf).or_else(|| std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from)) {
            Some(p) => p,
            None => {
                return Err("the ONNX Runtime library was not found: set ORT_DYLIB_PATH to its file \
                    (for example site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1 after `pip install onnxruntime`), \
                    or call tplsd_core::infer::init_runtime(Some(path))"
                    .to_string());
            }
        };
        if !path.is_file() {
            return Err(format!("{}: no such ONNX Runtime library file", path.display()));
        }
        let env = ort::init_from(&path)
            .map_err(|e| format!("{}: cannot load ONNX Runtime: {e}", path.display()))?
            .with_name("tplsd")
            .build()
            .map_err(|e| format!("{}: cannot create an ONNX Runtime environment: {e}", path.display()))?;
        Ok((path, env))
    });
    match (outcome, path) {
        (Err(e), _) => Err(Error::Runtime(e.clone())),
        (Ok((loaded, _)), Some(p)) if p != loaded => Err(Error::Runtime(format!(
            "ONNX Runtime is already loaded from {}; cannot load {} in the same process",
            loaded.display(),
            p.display()
        ))),
        (Ok((loaded, _)), _) => Ok(loaded.as_path()),
    }
}

fn environment() -> Result<&'static ort::environment::Environment> {
    init_runtime(None)?;
    match RUNTIME.get() {
        Some(Ok((_, env))) => Ok(env),
        _ => unreachable!("init_runtime succeeded"),
    }
}

/// Where the model runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Provider {
    /// ONNX Runtime's CPU provider.
    #[default]
    Cpu,
    /// CUDA device `n`; needs the cargo feature `cuda` and a CUDA build of ONNX Runtime.
    Cuda(i32),
}

impl std::str::FromStr for Provider {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(Provider::Cpu),
            "cuda" => Ok(Provider::Cuda(0)),
            s => s.strip_prefix("cuda:").and_then(|n| n.parse().ok()).map(Provider::Cuda).ok_or_else(|| {
                Error::InvalidValue(format!("unknown execution provider {s:?}; expected cpu, cuda or cuda:N"))
            }),
        }
    }
}

/// Builds a [`Detector`].
#[derive(Clone, Debug)]
pub struct DetectorBuilder {
    model: ModelSource,
    spec: Option<ModelSpec>,
    provider: Provider,
    threads: usize,
}

#[derive(Clone, Debug)]
enum ModelSource {
    File(PathBuf),
    Bytes(Vec<u8>),
}

impl DetectorBuilder {
    /// Uses this spec instead of the one in the model's metadata.
    pub fn spec(mut self, spec: ModelSpec) -> Self {
        self.spec = Some(spec);
        self
    }
    /// Execution provider (default CPU).
    pub fn provider(mut self, provider: Provider) -> Self {
        self.provider = provider;
        self
    }
    /// ONNX Runtime intra-op threads; 0 (default) lets ONNX Runtime choose.
    pub fn threads(mut self, threads: usize) -> Self {
        self.threads = threads;
        self
    }

    /// Loads the model and checks it against its spec.
    pub fn build(self) -> Result<Detector> {
        let env = environment()?;
        let origin = match &self.model {
            ModelSource::File(p) => p.display().to_string(),
            ModelSource::Bytes(_) => "<model bytes>".to_string(),
        };
        // A spec from the model's metadata is validated as it is parsed (`from_json`); one given in
        // code here, before the model loads.
        if let Some(spec) = &self.spec {
            spec.validate().map_err(|e| e.context(&origin))?;
        }
        let ctx = |e: ort::Error<_>| Error::Runtime(format!("{origin}: {e}"));
        let mut b = Session::builder(env).map_err(|e| Error::Runtime(format!("{origin}: {e}")))?;
        b = b.with_optimization_level(GraphOptimizationLevel::Level3).map_err(ctx)?;
        if self.threads > 0 {
            b = b.with_intra_threads(self.threads).map_err(ctx)?;
        }
        if let Provider::Cuda(device) = self.provider {
            b = register_cuda(b, device).map_err(|e| Error::Runtime(format!("{origin}: {e}")))?;
        }
        let session = match &self.model {
            ModelSource::File(p) => {
                if !p.is_file() {
                    return Err(Error::io(
                        p,
                        std::io::Error::new(std::io::ErrorKind::NotFound, "model file not found"),
                    ));
                }
                b.commit_from_file(p)
            }
            ModelSource::Bytes(bytes) => b.commit_from_memory(bytes),
        }
        .map_err(|e| Error::Runtime(format!("{origin}: cannot load the model: {e}")))?;

        let spec = match self.spec {
            Some(s) => s,
            None => match session.metadata().ok().and_then(|m| m.custom(spec::METADATA_KEY)) {
                Some(json) => ModelSpec::from_json(&json, Path::new(&origin))?,
                None => {
                    return Err(Error::Model(format!(
                        "{origin} has no {:?} metadata; give a spec: a preset (\"tplsd\", \"mlsd\") or a JSON file",
                        spec::METADATA_KEY
                    )));
                }
            },
        };
        Detector::check(session, spec, &origin)
    }
}

#[cfg(feature = "cuda")]
fn register_cuda(
    b: ort::session::builder::SessionBuilder,
    device: i32,
) -> std::result::Result<ort::session::builder::SessionBuilder, String> {
    let ep = ort::ep::CUDA::default().with_device_id(device).build().error_on_failure();
    b.with_execution_providers([ep]).map_err(|e| e.to_string())
}

#[cfg(not(feature = "cuda"))]
fn register_cuda(
    _: ort::session::builder::SessionBuilder,
    _: i32,
) -> std::result::Result<ort::session::builder::SessionBuilder, String> {
    Err("this build of tplsd-core has no CUDA support (cargo feature `cuda`)".into())
}

/// A line segment detector around one ONNX model. Safe to share between threads; calls are
/// serialised on the model's session.
///
/// ```no_run
/// use tplsd_core::infer::{Detector, ModelSpec};
///
/// let detector = Detector::builder("mlsd_tiny_512_maps.onnx").spec(ModelSpec::mlsd()).build()?;
/// let image = image::open("photo.jpg").unwrap();
/// for s in detector.detect(&image)? {
///     println!("{:?} -> {:?} ({:.2})", s.start, s.end, s.score);
/// }
/// # Ok::<(), tplsd_core::Error>(())
/// ```
#[derive(Debug)]
pub struct Detector {
    session: Mutex<Session>,
    spec: ModelSpec,
    input_name: String,
    input_size: [usize; 2],
}

/// tplsd's default model (ONNX, with its [`ModelSpec`] in the metadata; see `MODEL_CARD.md`),
/// embedded by the cargo feature `default-model`. Without the feature, load the same file,
/// `python/tplsd/models/default.onnx` in the repository (or `tplsd/models/default.onnx` inside the
/// installed Python package), with [`Detector::builder`].
#[cfg(feature = "default-model")]
pub const DEFAULT_MODEL: &[u8] =
    include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/../../python/tplsd/models/default.onnx"));

/// The raw outputs of one model run, by output name.
pub type Outputs = HashMap<String, ArrayD<f32>>;

impl Detector {
    /// A builder for the model file at `path`.
    pub fn builder(path: impl AsRef<Path>) -> DetectorBuilder {
        DetectorBuilder {
            model: ModelSource::File(path.as_ref().to_path_buf()),
            spec: None,
            provider: Provider::Cpu,
            threads: 0,
        }
    }

    /// A builder for a model held in memory (an embedded model, say).
    pub fn builder_from_bytes(bytes: impl Into<Vec<u8>>) -> DetectorBuilder {
        DetectorBuilder { model: ModelSource::Bytes(bytes.into()), spec: None, provider: Provider::Cpu, threads: 0 }
    }

    /// A builder for tplsd's default model, embedded in the binary by the cargo feature
    /// `default-model` (see [`DEFAULT_MODEL`]).
    #[cfg(feature = "default-model")]
    pub fn default_builder() -> DetectorBuilder {
        Self::builder_from_bytes(DEFAULT_MODEL)
    }

    fn check(session: Session, spec: ModelSpec, origin: &str) -> Result<Detector> {
        let input = match &spec.input_name {
            Some(name) => session.inputs().iter().find(|i| i.name() == name),
            None => session.inputs().first(),
        }
        .ok_or_else(|| {
            let names: Vec<_> = session.inputs().iter().map(|i| i.name().to_string()).collect();
            Error::Model(format!("{origin}: input {:?} not found; the model's inputs are {names:?}", spec.input_name))
        })?;
        let shape: Vec<i64> = input.dtype().tensor_shape().map(|s| s.iter().copied().collect()).unwrap_or_default();
        if shape.len() != 4 {
            return Err(Error::Model(format!(
                "{origin}: input {:?} has shape {shape:?}; expected 4 axes",
                input.name()
            )));
        }
        let (hw, c) = match spec.layout {
            Layout::Nchw => ([shape[2], shape[3]], shape[1]),
            Layout::Nhwc => ([shape[1], shape[2]], shape[3]),
        };
        if c >= 0 && c as usize != spec.channels() {
            return Err(Error::Model(format!(
                "{origin}: input has {c} channels, the spec's colour format {:?} has {}",
                spec.color,
                spec.channels()
            )));
        }
        let input_size = match spec.input_size {
            Some(s) => {
                if hw.iter().zip(s).any(|(&m, s)| m >= 0 && m as usize != s) {
                    return Err(Error::Model(format!(
                        "{origin}: spec input size {s:?} differs from the model's {hw:?}"
                    )));
                }
                s
            }
            None if hw.iter().all(|&d| d > 0) => [hw[0] as usize, hw[1] as usize],
            None => {
                return Err(Error::Model(format!(
                    "{origin}: the input size is dynamic ({hw:?}); set input_size in the spec"
                )));
            }
        };
        let outputs: Vec<String> = session.outputs().iter().map(|o| o.name().to_string()).collect();
        for name in [Some(&spec.root_output), Some(&spec.disp_output), spec.line_output.as_ref()].into_iter().flatten()
        {
            if !outputs.contains(name) {
                return Err(Error::Model(format!(
                    "{origin}: output {name:?} not found; the model's outputs are {outputs:?}"
                )));
            }
        }
        let input_name = input.name().to_string();
        Ok(Detector { session: Mutex::new(session), spec, input_name, input_size })
    }

    /// The model's spec.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// The input `[height, width]` images are resized to.
    pub fn input_size(&self) -> [usize; 2] {
        self.input_size
    }

    /// The input tensor this detector gives its model for `image` (resized, normalised, laid out).
    pub fn preprocess(&self, image: &DynamicImage) -> ndarray::Array4<f32> {
        preprocess::to_tensor(image, &self.spec, self.input_size)
    }

    /// Runs preprocessing and the model; returns every output by name (integer outputs as f32).
    pub fn run(&self, image: &DynamicImage) -> Result<Outputs> {
        if image.width() == 0 || image.height() == 0 {
            return Err(Error::Shape(format!(
                "image is {}x{}; it needs at least one pixel",
                image.width(),
                image.height()
            )));
        }
        let tensor = preprocess::to_tensor(image, &self.spec, self.input_size);
        // A run that fails is an inference error, not a failure to load the runtime.
        let failed = |e: ort::Error| Error::Inference(format!("{}: {e}", self.input_name));
        let input = Tensor::from_array(tensor).map_err(failed)?;
        let mut session = self.session.lock().map_err(|_| Error::Inference("a previous run panicked".into()))?;
        let outputs = session.run(ort::inputs![self.input_name.as_str() => input]).map_err(failed)?;
        let mut out = Outputs::new();
        for (name, value) in outputs.iter() {
            // Integer outputs (peak indices of graphs with decoding baked in) are exact in f32 below 2^24.
            let a = if let Ok(a) = value.try_extract_array::<f32>() {
                a.to_owned()
            } else if let Ok(a) = value.try_extract_array::<i32>() {
                a.mapv(|v| v as f32)
            } else if let Ok(a) = value.try_extract_array::<i64>() {
                a.mapv(|v| v as f32)
            } else {
                return Err(Error::Model(format!("output {name:?} is not a float or integer tensor")));
            };
            out.insert(name.to_string(), a);
        }
        Ok(out)
    }

    /// Decodes this model's outputs for `image` with `cfg` (its `scale` is replaced by image size /
    /// map size; with `refine.edge_px` or `refine.edge_extend_px` on, the image's [`gray`] is made
    /// for them).
    pub fn decode_outputs(&self, outputs: &Outputs, image: &DynamicImage, cfg: &DecodeConfig) -> Result<Vec<Segment>> {
        let get =
            |name: &str| outputs.get(name).ok_or_else(|| Error::Model(format!("output {name:?} missing from the run")));
        let line = self.spec.line_output.as_deref().map(get).transpose()?;
        let mut maps = Maps::from_dyn(
            get(&self.spec.root_output)?.view(),
            get(&self.spec.disp_output)?.view(),
            line.map(|l| l.view()),
        )
        .map_err(|e| Error::Model(e.to_string()))?;
        let (mh, mw) = maps.dim();
        let cfg = DecodeConfig {
            scale: [image.width() as f32 / mw as f32, image.height() as f32 / mh as f32],
            ..cfg.clone()
        };
        let gray = cfg.needs_image().is_some().then(|| gray(image));
        if let Some(g) = &gray {
            maps = maps.with_image(g.view())?;
        }
        decode::decode(&maps, &cfg)
    }

    /// Detects the segments of an image with the spec's decoder settings, best first, in image pixels.
    pub fn detect(&self, image: &DynamicImage) -> Result<Vec<Segment>> {
        self.detect_with(image, &self.spec.decode)
    }

    /// Detects with other decoder settings.
    pub fn detect_with(&self, image: &DynamicImage, cfg: &DecodeConfig) -> Result<Vec<Segment>> {
        let outputs = self.run(image)?;
        self.decode_outputs(&outputs, image, cfg)
    }
}

/// The default of [`max_image_pixels`]: the size at which PIL refuses an image as a possible
/// decompression bomb (2 x `PIL.Image.MAX_IMAGE_PIXELS`), about 179 megapixels.
pub const DEFAULT_MAX_IMAGE_PIXELS: u64 = 178_956_970;

static MAX_IMAGE_PIXELS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(DEFAULT_MAX_IMAGE_PIXELS);

/// The largest image (width x height) [`open_image`] decodes; larger files are refused from their
/// header, before any pixel memory is allocated.
pub fn max_image_pixels() -> u64 {
    MAX_IMAGE_PIXELS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Sets [`max_image_pixels`] for the whole process (`u64::MAX`: no limit).
pub fn set_max_image_pixels(pixels: u64) {
    MAX_IMAGE_PIXELS.store(pixels, std::sync::atomic::Ordering::Relaxed);
}

/// Opens an image file, with the file's name in any error. The header is read first: an image
/// over [`max_image_pixels`] is refused with [`Error::Image`] before its pixels are decoded, and
/// the decoder's allocations stay within what that many pixels need.
pub fn open_image(path: impl AsRef<Path>) -> Result<DynamicImage> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_image(&bytes, path)
}

/// Decodes an image held in memory (any format the `image` crate reads here) as [`open_image`]
/// does; `origin` names it in errors.
pub fn decode_image(bytes: &[u8], origin: &Path) -> Result<DynamicImage> {
    let image_err = |message: String| Error::Image { path: origin.to_path_buf(), message };
    let reader =
        || image::ImageReader::new(std::io::Cursor::new(bytes)).with_guessed_format().map_err(|e| Error::io(origin, e));
    let (w, h) = reader()?.into_dimensions().map_err(|e| image_err(e.to_string()))?;
    let limit = max_image_pixels();
    if w as u64 * h as u64 > limit {
        return Err(image_err(format!(
            "{w} x {h} pixels is over the limit of {limit} pixels (a decompression bomb?); raise it with \
             set_max_image_pixels (Python: tplsd.set_max_image_pixels) if the image is genuine"
        )));
    }
    let mut r = reader()?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(w);
    limits.max_image_height = Some(h);
    // 16 bytes per pixel covers every decoded format (RGBA f32); the margin covers decoder state.
    limits.max_alloc = Some((w as u64 * h as u64).saturating_mul(16).saturating_add(64 << 20));
    r.limits(limits);
    r.decode().map_err(|e| image_err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn providers_parse() {
        assert_eq!("cpu".parse::<Provider>().unwrap(), Provider::Cpu);
        assert_eq!("cuda:1".parse::<Provider>().unwrap(), Provider::Cuda(1));
        assert!("tpu".parse::<Provider>().is_err());
    }

    #[test]
    fn an_image_over_the_pixel_limit_is_refused_from_its_header() {
        let dir = std::env::temp_dir().join(format!("tplsd-bomb-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("big.png");
        image::RgbImage::new(300, 200).save(&path).unwrap();
        set_max_image_pixels(300 * 200 - 1);
        let e = open_image(&path).unwrap_err();
        set_max_image_pixels(DEFAULT_MAX_IMAGE_PIXELS);
        assert!(matches!(e, Error::Image { .. }) && e.to_string().contains("over the limit"), "{e}");
        assert_eq!(open_image(&path).unwrap().width(), 300);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn missing_image_names_the_file() {
        let e = open_image("/no/such/image.png").unwrap_err();
        assert!(e.to_string().contains("/no/such/image.png"), "{e}");
    }
}
