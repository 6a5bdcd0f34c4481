"""Training TP-LSD models (needs the ``train`` extra: torch, torchvision, onnx, onnxscript,
tensorboard).

- :mod:`tplsd.train.models`: the networks (``create_model("res34" | "lite" | "hg" | "tiny" | "mobile")``);
- :mod:`tplsd.train.losses`: the paper's losses, targets from :func:`tplsd.encode`;
- :mod:`tplsd.train.data`: datasets (synthetic, Wireframe, YorkUrban) and augmentation;
- :mod:`tplsd.train.trainer`: the loop behind ``tplsd train`` (configs, checkpoints, DDP);
- :mod:`tplsd.train.export`: ONNX export with the model's spec in its metadata;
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
