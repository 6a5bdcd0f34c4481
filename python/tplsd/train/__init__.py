"""Training TP-LSD models (needs the ``train`` extra: torch, torchvision, onnx, onnxscript,
tensorboard).

- :mod:`tplsd.train.models`: the networks (``create_model("res34" | "lite" | "hg" | "tiny")``);
- :mod:`tplsd.train.losses`: the paper's losses, targets from :func:`tplsd.encode`;
- :mod:`tplsd.train.data`: datasets (synthetic, Wireframe, YorkUrban) and augmentation;
- :mod:`tplsd.train.trainer`: the loop behind ``tplsd train`` (configs, checkpoints, DDP);
- :mod:`tplsd.train.export`: ONNX export with the model's spec in its metadata.
"""
