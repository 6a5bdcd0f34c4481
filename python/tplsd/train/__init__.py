"""Training TP-LSD models (needs the ``train`` extra: torch, torchvision, onnx, onnxscript,
tensorboard).

- :mod:`tplsd.train.models`: the networks (``create_model("res34" | "lite" | "hg" | "tiny" | "mobile")``);
- :mod:`tplsd.train.losses`: the paper's losses, targets from :func:`tplsd.encode`;
- :mod:`tplsd.train.data`: datasets (synthetic, Wireframe, YorkUrban) and augmentation;
- :mod:`tplsd.train.trainer`: the loop behind ``tplsd train`` (configs, checkpoints, DDP);
- :mod:`tplsd.train.export`: ONNX export with the model's spec in its metadata;
- :mod:`tplsd.train.quantize`: 8-bit convolutions for CPU speed (``tplsd quantize``; needs onnx, not torch);
- :mod:`tplsd.train.recipe`: a whole training (teacher labels, stages, export) in one file.
"""

from pathlib import Path
from typing import List

#: The bundled TOML configs (``tplsd train --config NAME``).
CONFIG_DIR = Path(__file__).parent / "configs"


def list_configs() -> List[str]:
    """The names of the bundled configs, sorted. Kept here, free of torch, so ``tplsd --help``
    can list them without importing the training stack."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def list_recipes() -> List[str]:
    """The names of the bundled recipes (``tplsd train --recipe NAME``), free of torch too."""
    return sorted(p.stem for p in (Path(__file__).parent / "recipes").glob("*.toml"))


def read_toml(name_or_path: str, folder: Path, kind: str) -> "tuple[Path, dict]":
    """``(path, table)`` of a TOML file, or of the bundled ``folder/NAME.toml``; ``kind`` ("config",
    "recipe") names it in the errors (``FileNotFoundError``, ``ValueError`` for bad TOML)."""
    import sys

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib

    path = Path(name_or_path)
    if not path.exists() and (folder / f"{name_or_path}.toml").exists():
        path = folder / f"{name_or_path}.toml"
    if not path.exists():
        names = ", ".join(sorted(p.stem for p in folder.glob("*.toml")))
        raise FileNotFoundError(f"{kind} {name_or_path!r} is neither a file nor a bundled {kind} ({names})")
    try:
        return path, tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{path}: invalid TOML: {e}") from None
