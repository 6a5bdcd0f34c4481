"""Training TP-LSD models (needs the ``train`` extra: torch, torchvision, onnx, onnxscript).

- :mod:`tplsd.train.models`: the networks (``create_model("res34" | "lite" | "tiny")``);
- :mod:`tplsd.train.losses`: the paper's losses, targets from :func:`tplsd.encode`;
- :mod:`tplsd.train.export`: ONNX export with the model's spec in its metadata.
"""
