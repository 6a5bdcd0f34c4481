"""Shared fixtures: the read-only data folder (``$TPLSD_SHARED``, default ``../shared``)."""

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _shared_dir() -> Path:
    return Path(os.environ.get("TPLSD_SHARED", REPO.parent / "shared"))


@pytest.fixture(scope="session")
def shared() -> Path:
    d = _shared_dir()
    if not (d / "REFERENCE.md").is_file():
        if os.environ.get("CI"):
            pytest.fail(f"shared data not found at {d} (set TPLSD_SHARED); CI must have it")
        pytest.skip(f"shared data not found at {d}; set TPLSD_SHARED to run this test")
    return d


@pytest.fixture(scope="session")
def wireframe(shared) -> Path:
    return shared / "data" / "wireframe"


@pytest.fixture(scope="session")
def mlsd_dir(shared) -> Path:
    return shared / "models" / "mlsd"


@pytest.fixture(scope="session")
def mlsd512(mlsd_dir):
    import tplsd

    return tplsd.Detector(mlsd_dir / "mlsd_tiny_512_maps.onnx", spec="mlsd")


def require(module: str):
    """Import ``module``; a test that needs it skips without it, except in CI, where it fails."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail(f"{module} is not installed; CI installs it (make install-test)")
        pytest.skip(f"{module} is not installed (pip install torch torchvision onnx onnxscript)")
