"""Finding the ONNX Runtime library that tplsd's Rust core loads at run time."""

from __future__ import annotations

import glob
import os

from . import _core


def library_path() -> str:
    """The ONNX Runtime shared library: ``$ORT_DYLIB_PATH``, else the one inside the installed
    ``onnxruntime`` Python package."""
    env = os.environ.get("ORT_DYLIB_PATH")
    if env:
        return env
    try:
        import onnxruntime
    except ImportError as e:  # pragma: no cover - onnxruntime is a dependency
        raise _core.RuntimeLoadError(
            "ONNX Runtime not found: pip install onnxruntime, or set ORT_DYLIB_PATH to libonnxruntime"
        ) from e
    capi = os.path.join(os.path.dirname(onnxruntime.__file__), "capi")
    names = ("libonnxruntime.so.*", "libonnxruntime.*.dylib", "onnxruntime.dll")
    found = sorted(p for n in names for p in glob.glob(os.path.join(capi, n)))
    if not found:
        raise _core.RuntimeLoadError(f"no ONNX Runtime library in {capi}; set ORT_DYLIB_PATH to libonnxruntime")
    return found[-1]


_loaded: str | None = None


def ensure() -> str:
    """Loads ONNX Runtime once per process and returns the library's path."""
    global _loaded
    if _loaded is None:
        _loaded = _core.init_runtime(library_path())
    return _loaded
