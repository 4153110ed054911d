"""ONNX models through onnxruntime: sessions, preprocessing per card, depth estimation.

One loader (:func:`load_onnx_model`) creates the ``onnxruntime.InferenceSession``
with the execution providers asked for (never a silent fallback to another one),
checks the model's tensors against its card (``model_card.py``,
``docs/model-card.md``) and preprocesses frames as the card says.
:class:`OnnxDepthEstimator` is the ``onnx`` depth estimator.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from breathvl.errors import BreathVLError
from breathvl.perception.base import Z_DEPTH_RESPONSE, check_frame
from breathvl.perception.model_card import (
    DepthCard,
    InputSpec,
    InvalidModel,
    LandmarkCard,
    ModelCard,
    load_card,
)

DEFAULT_PROVIDERS: tuple[str, ...] = ("CPUExecutionProvider",)

#: A provider name, or (name, options) as onnxruntime accepts.
Provider = str | tuple[str, dict[str, Any]]

_DTYPES: dict[str, type[np.floating[Any]]] = {"tensor(float)": np.float32,
                                               "tensor(float16)": np.float16}


class ProviderUnavailable(BreathVLError):
    """An execution provider was asked for that this onnxruntime build cannot use."""


def _provider_name(p: Provider) -> str:
    return p if isinstance(p, str) else p[0]


def create_session(model_path: str | Path, providers: Sequence[Provider] | None = None,
                   intra_op_threads: int | None = None) -> ort.InferenceSession:
    """An onnxruntime session on exactly the execution providers asked for.

    Args:
        model_path: the ``.onnx`` file.
        providers: provider names (or ``(name, options)`` pairs) in priority order;
            None = ``["CPUExecutionProvider"]``.
        intra_op_threads: threads per operator; None or 0 = onnxruntime's default.
    Raises:
        ProviderUnavailable: a provider that is not in this build (the message lists
            the available ones), or one that the session silently dropped (e.g. CUDA
            libraries missing at run time).
        InvalidModel: onnxruntime cannot load the file.
    """
    wanted = list(providers) if providers is not None else list(DEFAULT_PROVIDERS)
    if not wanted:
        raise ProviderUnavailable("no execution provider given; pass at least one, e.g. "
                                  "['CPUExecutionProvider']")
    available = ort.get_available_providers()
    missing = [_provider_name(p) for p in wanted if _provider_name(p) not in available]
    if missing:
        raise ProviderUnavailable(
            f"execution provider(s) {missing} not available in this onnxruntime "
            f"{ort.__version__}; available: {available}")
    opts = ort.SessionOptions()
    if intra_op_threads:
        if intra_op_threads < 0:
            raise InvalidModel(f"intra_op_threads must be >= 0, got {intra_op_threads}")
        opts.intra_op_num_threads = int(intra_op_threads)
    opts.log_severity_level = 3
    try:
        session = ort.InferenceSession(str(model_path), sess_options=opts, providers=wanted)
    except Exception as err:  # onnxruntime raises its own untyped errors
        raise InvalidModel(f"onnxruntime cannot load {model_path}: {err}") from None
    got = session.get_providers()
    dropped = [_provider_name(p) for p in wanted if _provider_name(p) not in got]
    if dropped:
        raise ProviderUnavailable(
            f"onnxruntime could not start execution provider(s) {dropped} for "
            f"{model_path} (it would have fallen back to {got}); check the drivers and "
            f"libraries, or ask for {got}")
    return session


def resize_to_input(frame: NDArray[np.uint8], spec: InputSpec) -> NDArray[np.uint8]:
    """The (H, W, 3) uint8 frame resized to the model input's ``spec.width`` x
    ``spec.height`` (cv2.INTER_AREA), the first step of :func:`preprocess`; training
    data is resized by this same function."""
    h, w = frame.shape[:2]
    if (w, h) == (spec.width, spec.height):
        return frame
    return np.asarray(cv2.resize(frame, (spec.width, spec.height),
                                 interpolation=cv2.INTER_AREA), np.uint8)


def preprocess(frame: NDArray[np.uint8], spec: InputSpec,
               dtype: type[np.floating[Any]] = np.float32) -> NDArray[np.floating[Any]]:
    """The model input tensor of an RGB frame, as ``spec`` says.

    Args:
        frame: (H, W, 3) uint8 RGB.
        spec: the card's ``input``.
        dtype: the tensor's element type (float32 or float16).
    Returns:
        (1, 3, spec.height, spec.width) for NCHW or (1, spec.height, spec.width, 3)
        for NHWC: ``(pixel * scale - mean[c]) / std[c]`` in ``spec.color`` order.
    """
    img = resize_to_input(frame, spec)
    if spec.color == "BGR":
        img = img[..., ::-1]
    x = img.astype(np.float32) * np.float32(spec.scale)
    x -= np.asarray(spec.mean, dtype=np.float32)
    x /= np.asarray(spec.std, dtype=np.float32)
    if spec.layout == "NCHW":
        x = x.transpose(2, 0, 1)
    return np.ascontiguousarray(x[None], dtype=dtype)


def _static_dims(shape: Sequence[object]) -> list[int | None]:
    return [d if isinstance(d, int) and d > 0 else None for d in shape]


def _pick(items: Sequence[Any], name: str | None, what: str, path: Path) -> Any:
    names = [i.name for i in items]
    if name is None:
        if len(items) != 1:
            raise InvalidModel(
                f"model {path} has {len(items)} {what}s {names}; name the one to use in "
                f"the card's {what}.name")
        return items[0]
    for i in items:
        if i.name == name:
            return i
    raise InvalidModel(f"model {path} has no {what} tensor {name!r} (the card's {what}.name); "
                       f"its {what}s are {names}")


def _check_shape(actual: Sequence[object], expected: Sequence[int | None], what: str,
                 path: Path) -> None:
    dims = _static_dims(actual)
    ok = len(dims) == len(expected) and all(
        a is None or e is None or a == e for a, e in zip(dims, expected, strict=True))
    if not ok:
        shown = ["?" if e is None else e for e in expected]
        raise InvalidModel(f"model {path}: {what} tensor has shape {list(actual)} but its card "
                           f"declares {shown}")


@dataclass(frozen=True)
class OnnxModel:
    """A loaded ONNX model with its card, ready to run on frames.

    Attributes:
        path: the ``.onnx`` file.
        card: its validated card.
        session: the onnxruntime session.
        input_name, output_name: the tensors used.
        input_dtype: float32 or float16, the model input's element type.
    """

    path: Path
    card: ModelCard
    session: ort.InferenceSession
    input_name: str
    output_name: str
    input_dtype: type[np.floating[Any]]

    def run(self, frame: NDArray[np.uint8]) -> NDArray[np.float32]:
        """The raw output tensor (as float32) for an (H, W, 3) uint8 RGB frame.

        Raises BadFrame for a frame that is not (H, W, 3) uint8.
        """
        frame = check_frame(frame)
        x = preprocess(frame, self.card.input, self.input_dtype)
        try:
            (y,) = self.session.run([self.output_name], {self.input_name: x})
        except Exception as err:  # onnxruntime's untyped runtime errors
            raise InvalidModel(f"model {self.path} failed to run: {err}") from None
        return np.asarray(y, dtype=np.float32)


def load_onnx_model(model_path: str | Path, task: str,
                    providers: Sequence[Provider] | None = None,
                    intra_op_threads: int | None = None) -> OnnxModel:
    """Load ``model_path`` and its card, and check the model against the card.

    Args:
        model_path: the ``.onnx`` file (its card is the same stem with ``.json``).
        task: ``depth`` or ``landmarks``; the card must declare it.
        providers, intra_op_threads: as :func:`create_session`.
    Raises:
        InvalidModel: missing files, invalid card, checksum mismatch, input or output
            tensors absent or of another shape or type than the card declares.
        ProviderUnavailable: see :func:`create_session`.
    """
    path = Path(model_path)
    card = load_card(path, task=task)
    session = create_session(path, providers, intra_op_threads)
    inp = _pick(session.get_inputs(), card.input.name, "input", path)
    out = _pick(session.get_outputs(), card.output.name, "output", path)
    if inp.type not in _DTYPES:
        raise InvalidModel(f"model {path}: input {inp.name!r} is {inp.type}; only float32 and "
                           "float16 inputs are supported")
    spec = card.input
    if spec.layout == "NCHW":
        _check_shape(inp.shape, [1, 3, spec.height, spec.width], "input", path)
    else:
        _check_shape(inp.shape, [1, spec.height, spec.width, 3], "input", path)
    if isinstance(card, DepthCard):
        if len(out.shape) == 4:
            _check_shape(out.shape, [1, 1, None, None], "output", path)
        else:
            _check_shape(out.shape, [1, None, None], "output", path)
    elif isinstance(card, LandmarkCard):
        n = len(card.output.names)
        if card.output.format == "points":
            _check_shape(out.shape, [1, n, 3], "output", path)
        else:
            _check_shape(out.shape, [1, n, None, None], "output", path)
    return OnnxModel(path=path, card=card, session=session, input_name=inp.name,
                     output_name=out.name, input_dtype=_DTYPES[inp.type])


class OnnxDepthEstimator:
    """Relative depth from an ONNX model (``name = "onnx"``), a DepthEstimator.

    The model's output (``(1, 1, h, w)`` or ``(1, h, w)``) is resized back to the
    frame size with bilinear interpolation (cv2.INTER_LINEAR) and, for an
    ``inverse_depth`` model, converted to depth as ``1 / max(v, eps)``. ``eps`` is
    1e-6 times the largest value of the map (1e-12 at least), so the conversion does
    not depend on the model's unknown scale. Output values that are not finite are
    taken as 0, and every value is clamped to at least ``eps`` before the
    conversion, so the result is always positive float32.
    """

    name = "onnx"
    response = Z_DEPTH_RESPONSE  # the card contract: the model estimates z-depth
    undistorts = False           # the output is in the frame's own pixels

    def __init__(self, model_path: str | Path, providers: Sequence[Provider] | None = None,
                 intra_op_threads: int | None = None) -> None:
        self.model = load_onnx_model(model_path, "depth", providers, intra_op_threads)
        card = self.model.card
        assert isinstance(card, DepthCard)
        self.kind = card.output.kind

    def estimate(self, frame: NDArray[np.uint8]) -> NDArray[np.float32]:
        """(H, W, 3) uint8 RGB -> (H, W) float32 relative z-depth, positive, larger is
        farther, unknown scale. Raises BadFrame (bad frame), InvalidModel (the
        output's shape is not (1, 1, h, w) or (1, h, w))."""
        frame = check_frame(frame)
        y = self.model.run(frame)
        if y.ndim == 4 and y.shape[:2] == (1, 1):
            m = y[0, 0]
        elif y.ndim == 3 and y.shape[0] == 1:
            m = y[0]
        else:
            raise InvalidModel(f"depth model {self.model.path} returned shape {y.shape}; "
                               "expected (1, 1, h, w) or (1, h, w)")
        h, w = frame.shape[:2]
        if m.shape != (h, w):
            m = cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR)
        m = np.where(np.isfinite(m), m, 0.0).astype(np.float32)
        eps = np.float32(max(1e-6 * float(m.max(initial=0.0)), 1e-12))
        if self.kind == "inverse_depth":
            out = 1.0 / np.maximum(m, eps)
        else:
            out = np.maximum(m, eps)
        return out.astype(np.float32)
