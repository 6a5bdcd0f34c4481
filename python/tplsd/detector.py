"""Running a line detector on images: :class:`Detector`, :func:`detect` and :class:`Detection`."""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, Optional, Union

import numpy as np

from . import _core, _runtime
from .codec import _over

if TYPE_CHECKING:
    if sys.version_info >= (3, 11):
        from typing import Unpack
    else:
        from typing_extensions import Unpack

    from PIL.Image import Image as PILImage

    from .codec import DecodeOptions

# What detect() reads: an image file's path, a numpy array or a PIL image.
ImageLike = Union[str, "os.PathLike[str]", np.ndarray, "PILImage"]


def _shortest(a: np.ndarray) -> np.ndarray:
    """float64 values of the shortest decimals that round-trip ``a``'s float32 values (numpy's ``str``)."""
    flat = np.asarray(a, dtype=np.float32).ravel()
    return np.array([float(str(v)) for v in flat], dtype=np.float64)


@dataclass
class Detection:
    """The segments found in one image, in image pixels, best first."""

    lines: np.ndarray
    """``(N, 4)`` float32: ``x1, y1, x2, y2``."""
    scores: np.ndarray
    """``(N,)`` float32 confidences."""
    width: int
    height: int
    filename: Optional[str] = None
    image: Any = field(default=None, repr=False)
    """The input image (array or PIL image) when one was given, for :meth:`draw`."""

    @property
    def points(self) -> np.ndarray:
        """``(N, 2, 2)``: ``[[x1, y1], [x2, y2]]`` per segment."""
        return self.lines.reshape(-1, 2, 2)

    def __len__(self) -> int:
        return len(self.scores)

    def to_dict(self) -> Dict[str, Any]:
        """The record ``tplsd detect --json`` writes and ``tplsd eval`` reads. Each value is the shortest
        decimal that reads back as the same float32, so that metrics on the file equal metrics on the
        detection (rounding to fewer digits ties scores and moves LAP's matches)."""
        return {
            "filename": self.filename,
            "width": self.width,
            "height": self.height,
            "lines": _shortest(self.lines).reshape(-1, 4).tolist(),
            "scores": _shortest(self.scores).tolist(),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    def __repr__(self) -> str:
        best = f", best score {float(self.scores[0]):.3f}" if len(self) else ""
        name = f"{self.filename!r}, " if self.filename else ""
        return f"Detection({name}{len(self)} segments, {self.width}x{self.height}{best})"

    def __eq__(self, other) -> bool:
        """Equal segments, scores, size and file name (the image itself is not compared)."""
        if not isinstance(other, Detection):
            return NotImplemented
        return (self.width, self.height, self.filename) == (other.width, other.height, other.filename) \
            and np.array_equal(self.lines, other.lines) and np.array_equal(self.scores, other.scores)

    __hash__ = None  # type: ignore[assignment]  # mutable arrays inside: unhashable, as a list

    def draw(self, image: Optional[ImageLike] = None, width: int = 2, color=(255, 64, 0)):
        """An overlay of the segments on ``image`` (default: the detected image) as a PIL image."""
        from PIL import ImageDraw

        src = image if image is not None else self.image
        if src is None and self.filename is not None:
            src = self.filename
        if src is None:
            raise _core.InvalidValueError("draw() needs the image: pass it, or detect from a path")
        im = _to_pil(src).convert("RGB")
        canvas = ImageDraw.Draw(im)
        for x1, y1, x2, y2 in self.lines.tolist():
            canvas.line([(x1, y1), (x2, y2)], fill=tuple(color), width=width)
        r = max(width, 2)
        for x, y in self.points.reshape(-1, 2).tolist():
            canvas.ellipse([x - r, y - r, x + r, y + r], fill=(0, 160, 255))
        return im


def _to_pil(src: ImageLike):
    from PIL import Image

    if isinstance(src, (str, os.PathLike)):
        try:
            im = Image.open(src)
            im.load()
        except FileNotFoundError:
            raise _core.TplsdIOError(f"{os.fspath(src)}: no such file") from None
        except (OSError, Image.DecompressionBombError) as e:
            raise _core.ImageError(f"{os.fspath(src)}: cannot read image: {e}") from None
        return im
    if isinstance(src, np.ndarray):
        a = src
        if a.dtype != np.uint8:
            a = (np.clip(a.astype(np.float32), 0, 1) * 255).astype(np.uint8) if a.dtype.kind == "f" else (a >> 8).astype(np.uint8)
        return Image.fromarray(a[..., :3] if a.ndim == 3 and a.shape[2] >= 3 else a.squeeze())
    return src


def _as_array(image: Any) -> np.ndarray:
    """A numpy image for the Rust core: uint8, uint16 or float32 (0..1), (H, W) or (H, W, C).

    PIL images: ``F`` (32-bit float) holds 0..1 like a float array; ``I`` and ``I;16`` variants
    (32-bit and 16-bit integers) must hold 0..65535 and are read as 16-bit; other modes are
    converted to RGB(A). Arrays of another byte order are read in native order."""
    if isinstance(image, np.ndarray):
        a = image
    elif hasattr(image, "mode") and hasattr(image, "size"):  # PIL
        try:
            image.load()  # a lazily opened file fails here, not in numpy
        except OSError as e:
            raise _core.ImageError(f"{getattr(image, 'filename', '') or 'PIL image'}: cannot read image: {e}") from None
        mode = image.mode
        if mode in ("I", "I;16", "I;16B", "I;16L", "I;16N"):
            a = np.asarray(image)
            if a.size and (a.min() < 0 or a.max() > 65535):
                raise _core.InvalidValueError(f"PIL image of mode {mode!r} holds {a.min()}..{a.max()}; expected 16-bit "
                                              "values (0..65535)")
            a = a.astype(np.uint16)
        elif mode == "F":
            a = np.asarray(image, np.float32)
        else:
            if mode not in ("L", "LA", "RGB", "RGBA"):
                image = image.convert("RGBA" if "A" in mode or "transparency" in image.info else "RGB")
            a = np.asarray(image)
    else:
        raise _core.InvalidValueError(f"cannot read an image from {type(image).__name__}; "
                                      "give a path, a numpy array or a PIL image")
    if a.dtype.byteorder not in ("=", "|") and a.dtype.byteorder != ("<" if np.little_endian else ">"):
        a = a.astype(a.dtype.newbyteorder("="))
    if a.dtype == np.float64 or a.dtype == np.float16:
        with np.errstate(over="ignore"):  # a value beyond float32 becomes inf, which the core refuses
            a = a.astype(np.float32)
    if a.dtype not in (np.uint8, np.uint16, np.float32):
        raise _core.InvalidValueError(f"image array has dtype {a.dtype}; expected uint8, uint16 or float (0..1)")
    return a


class Detector:
    """A line segment detector around an ONNX model.

    ``model`` is a path to an ``.onnx`` file (or its bytes); ``None``, the packaged default model.
    ``spec`` says how to run it: a preset
    (``"tplsd"``, ``"mlsd"``) or a JSON file; by default the spec stored in the model's metadata by
    ``tplsd export``. ``provider`` is ``"cpu"`` or ``"cuda[:N]"``; ``threads`` the ONNX Runtime
    intra-op threads (0: its default). Decoder settings given here (``threshold``, ``top_k``,
    ``min_length``, ``dedupe``, ...: :class:`~tplsd.DecodeOptions`) replace the spec's defaults for every call; a bad one raises
    here, not at the first call.

    >>> det = tplsd.Detector("mlsd_tiny_512_maps.onnx", spec="mlsd")   # doctest: +SKIP
    >>> det("photo.jpg").lines.shape                                     # doctest: +SKIP
    (87, 4)
    """

    def __init__(self, model: Union[str, os.PathLike, bytes, None] = None, spec: Optional[str] = None, *,
                 provider: str = "cpu", threads: int = 0, **options: Unpack[DecodeOptions]):
        _runtime.ensure()
        if model is None:
            model = _default_or_raise()
        if not isinstance(threads, int) or isinstance(threads, bool):
            raise _core.InvalidValueError(f"threads = {threads!r}: expected a whole number (0: ONNX Runtime's choice)")
        if isinstance(model, (bytes, bytearray)):
            self._det = _core.Detector(model_bytes=bytes(model), spec=spec, provider=provider, threads=threads)
        elif isinstance(model, (str, os.PathLike)):
            self._det = _core.Detector(model_path=os.fspath(model), spec=spec, provider=provider, threads=threads)
        else:
            raise _core.InvalidValueError(f"model = {type(model).__name__}: expected a path to an .onnx file or its bytes")
        self.options = {k: v for k, v in options.items() if v is not None}
        self._det.check_options(self.options)
        # What pickling needs to build the same detector again (in another process, say).
        self._args = (bytes(model) if isinstance(model, (bytes, bytearray)) else os.fspath(model), spec, provider, threads)

    def __reduce__(self):
        """Pickles as the model (its path, or its bytes), the spec, the provider, the threads and
        the options: the copy is built anew and gives identical results (multiprocessing, Dask,
        Ray, Spark)."""
        model, spec, provider, threads = self._args
        return (_rebuild, (model, spec, provider, threads, dict(self.options)))

    def __repr__(self) -> str:
        model = self._args[0]
        where = f"{len(model)} bytes" if isinstance(model, bytes) else repr(model)
        return f"Detector({where}, family={self.spec['family']!r}, input={self.input_size})"

    @property
    def spec(self) -> Dict[str, Any]:
        """The model spec in use (input size, normalisation, outputs, decoder defaults)."""
        return json.loads(self._det.spec_json)

    @property
    def input_size(self):
        """``(height, width)`` images are resized to."""
        return self._det.input_size

    def __call__(self, image: ImageLike, **options: Unpack[DecodeOptions]) -> Detection:
        return self.detect(image, **options)

    def detect(self, image: ImageLike, **options: Unpack[DecodeOptions]) -> Detection:
        """Detect the segments of one image: a path, a numpy array ``(H, W)`` / ``(H, W, 3|4)``
        (uint8, uint16 or float in 0..1; float values outside 0..1, NaN or infinity are refused)
        or a PIL image. ``options`` override decoder settings (``scale`` is the detector's own)."""
        opts = _over(self.options, options)
        if isinstance(image, (str, os.PathLike)):
            lines, scores, (w, h) = self._det.detect_path(os.fspath(image), opts)
            return Detection(lines, scores, w, h, filename=os.fspath(image))
        a = _as_array(image)
        lines, scores = self._det.detect_array(a, opts)
        return Detection(lines, scores, a.shape[1], a.shape[0], image=image)

    def preprocess(self, image: ImageLike) -> np.ndarray:
        """The input tensor the model gets for ``image`` (Rust preprocessing per the spec)."""
        if isinstance(image, (str, os.PathLike)):  # the same decoder as detect()
            return self._det.preprocess_path(os.fspath(image))
        return self._det.preprocess_array(_as_array(image))

    def run(self, image: ImageLike) -> Dict[str, np.ndarray]:
        """The model's raw outputs for one image, by output name (after Rust preprocessing)."""
        if isinstance(image, (str, os.PathLike)):
            return self._det.run_path(os.fspath(image))
        return self._det.run_array(_as_array(image))


def _rebuild(model, spec, provider, threads, options) -> "Detector":
    return Detector(model, spec, provider=provider, threads=threads, **options)


def _default_or_raise() -> Path:
    model = default_model_path()
    if model is None:
        raise _core.ModelError(
            "this build of tplsd has no default model (tplsd/models/default.onnx); pass model=PATH.onnx "
            "(and spec='mlsd' or 'tplsd' if the model has no tplsd_spec metadata)"
        )
    return model


def default_model_path() -> Optional[Path]:
    """The model shipped inside the package, if this build has one."""
    p = Path(__file__).with_name("models") / "default.onnx"
    return p if p.is_file() else None


_cache: Dict[Any, Detector] = {}


def detect(image: ImageLike, model: Union[str, os.PathLike, None] = None, *, spec: Optional[str] = None,
           **options: Unpack[DecodeOptions]) -> Detection:
    """Detect line segments in one image with ``model`` (default: the packaged model).

    Detectors are cached per ``(model, spec)``; ``options`` are decoder settings such as
    ``threshold``. See :class:`Detector` for the arguments.
    """
    if model is None:
        model = _default_or_raise()
    key = (os.fspath(model), spec)
    if key not in _cache:
        _cache[key] = Detector(model, spec)
    return _cache[key].detect(image, **options)


def label_images(det: Detector, paths, root: Union[str, os.PathLike], *, progress: bool = True):
    """Run ``det`` (a teacher) over image ``paths`` and return ``(records, failed)``: Wireframe-layout
    ground truth ``[{"filename", "width", "height", "lines", "scores"}]`` with file names relative
    to ``root`` (in the order given), and the paths that could not be read, which are skipped and
    named on stderr. ``scores`` are the teacher's score of each line (readers of the Wireframe
    layout ignore them; ``[targets] score_full`` in training uses them). Deterministic for a given
    model and settings (what ``tplsd label`` writes)."""
    import sys

    from tqdm.auto import tqdm

    root = Path(root).resolve()
    records, failed = [], []
    for path in tqdm(list(paths), desc="label", unit="img", file=sys.stderr, disable=not progress, mininterval=5):
        name = Path(path).resolve().relative_to(root).as_posix()
        try:
            r = det.detect(path)
        except (_core.TplsdError, OSError) as e:
            failed.append(Path(path))
            tqdm.write(f"skipped: {e}", file=sys.stderr)
            continue
        records.append({"filename": name, "width": r.width, "height": r.height,
                        "lines": r.lines.astype(float).round(2).tolist(),
                        "scores": r.scores.astype(float).round(4).tolist()})
    return records, failed
