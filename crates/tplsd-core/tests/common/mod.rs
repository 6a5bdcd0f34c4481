//! Test helpers: the shared data folder and the ONNX Runtime library.
#![allow(dead_code)]

use std::path::PathBuf;

/// `$TPLSD_SHARED`, else `../shared` beside the repository. `None` (with a message) where it is
/// missing outside CI; a panic in CI, where it must exist.
pub fn shared() -> Option<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let dir = std::env::var_os("TPLSD_SHARED").map(PathBuf::from).unwrap_or_else(|| root.join("../shared"));
    if dir.join("REFERENCE.md").is_file() {
        return Some(dir);
    }
    if std::env::var_os("CI").is_some() {
        panic!("shared data not found at {} (set TPLSD_SHARED); CI must have it", dir.display());
    }
    eprintln!("SKIPPED: shared data not found at {} (set TPLSD_SHARED to run this test)", dir.display());
    None
}

/// Loads ONNX Runtime from `ORT_DYLIB_PATH`, else from the `onnxruntime` Python package.
#[cfg(feature = "infer")]
pub fn init_ort() -> bool {
    let path = std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from).or_else(|| {
        let out = std::process::Command::new("python3")
            .args(["-c", "import onnxruntime, glob, os; print(sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), 'capi', 'libonnxruntime.so.*')))[-1])"])
            .output()
            .ok()?;
        out.status.success().then(|| PathBuf::from(String::from_utf8_lossy(&out.stdout).trim()))
    });
    match path {
        Some(p) => {
            tplsd_core::infer::init_runtime(Some(&p)).expect("ONNX Runtime loads");
            true
        }
        None if std::env::var_os("CI").is_some() => {
            panic!("ONNX Runtime not found: set ORT_DYLIB_PATH or pip install onnxruntime")
        }
        None => {
            eprintln!("SKIPPED: ONNX Runtime not found (set ORT_DYLIB_PATH or pip install onnxruntime)");
            false
        }
    }
}
