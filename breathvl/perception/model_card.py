"""The model card: the JSON file that says how to feed an ONNX model and read its output.

A model ``foo.onnx`` comes with ``foo.json`` next to it (same stem). The card is the
contract between whoever exports a model (a hospital, a training run) and the
library; ``docs/model-card.md`` documents it field by field. This module is the edge
where the JSON is parsed (pydantic, frozen models, unknown keys refused so that a
typo is reported instead of silently ignored); the rest of the library reads the
parsed, validated card.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, field_validator

from breathvl.errors import BreathVLError

CARD_FORMAT_VERSION = 1


class InvalidModel(BreathVLError):
    """An ONNX model or its card that cannot be used: missing file, invalid card,
    checksum mismatch, or tensors that do not match what the card declares."""


class _Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class InputSpec(_Strict):
    """How a frame becomes the model's input tensor.

    The (H, W, 3) uint8 RGB frame is resized (cv2.INTER_AREA) to ``width`` x
    ``height`` px, put in ``color`` channel order, converted to float as
    ``(pixel * scale - mean[c]) / std[c]`` (``mean``/``std`` in the model's channel
    order) and laid out as ``(1, 3, height, width)`` (NCHW) or ``(1, height, width,
    3)`` (NHWC).
    """

    name: str | None = None
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    layout: Literal["NCHW", "NHWC"] = "NCHW"
    color: Literal["RGB", "BGR"] = "RGB"
    scale: float = Field(default=1.0 / 255.0, gt=0)
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @field_validator("std")
    @classmethod
    def _positive_std(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(s <= 0 for s in v):
            raise ValueError(f"every std must be > 0, got {list(v)}")
        return v


class DepthOutputSpec(_Strict):
    """A depth model's output: (1, 1, h, w) or (1, h, w), any h, w.

    ``kind``: ``depth`` (larger is farther) or ``inverse_depth`` (disparity-like,
    larger is nearer; converted to depth as 1 / max(v, eps)).
    """

    name: str | None = None
    kind: Literal["depth", "inverse_depth"]


class LandmarkOutputSpec(_Strict):
    """A landmark model's output, one row or map per branch name, in ``names`` order.

    ``points``: (1, N, 3) rows (visibility, x, y) with x, y normalized to [0, 1] of
    the model input (corner origin: 0 = left/top edge, 1 = right/bottom edge).
    ``heatmaps``: (1, N, h, w); the position is the soft-argmax (weighted centroid of
    the map turned into probabilities, over a ``window``-px half-width around the
    peak, or the whole map when ``window`` is null) or, with ``position: argmax``,
    the peak refined to sub-pixel by a parabola through its neighbours; the
    visibility is the peak value. ``visibility`` says whether those values are
    logits (passed through a sigmoid) or probabilities (clipped to [0, 1]).
    """

    name: str | None = None
    format: Literal["points", "heatmaps"]
    names: list[str] = Field(min_length=1)
    visibility: Literal["logit", "probability"] = "probability"
    position: Literal["soft_argmax", "argmax"] = "soft_argmax"
    window: int | None = Field(default=None, ge=0)

    @field_validator("names")
    @classmethod
    def _unique_names(cls, v: list[str]) -> list[str]:
        dup = sorted({n for n in v if v.count(n) > 1})
        if dup:
            raise ValueError(f"branch names must be unique, repeated: {dup}")
        if any(not n.strip() for n in v):
            raise ValueError("branch names must not be empty")
        return v


class _CardBase(_Strict):
    format_version: Literal[1]
    name: str = Field(min_length=1)
    version: str = Field(min_length=1)
    input: InputSpec
    sha256: str = Field(pattern=r"^[0-9a-fA-F]{64}$")
    training: Any = None
    metrics: Any = None


class DepthCard(_CardBase):
    """Card of a relative depth estimator (``task: depth``)."""

    task: Literal["depth"]
    output: DepthOutputSpec


class LandmarkCard(_CardBase):
    """Card of an anatomical landmark detector (``task: landmarks``)."""

    task: Literal["landmarks"]
    output: LandmarkOutputSpec


ModelCard = DepthCard | LandmarkCard
_CARD_ADAPTER: TypeAdapter[DepthCard | LandmarkCard] = TypeAdapter(
    Annotated[DepthCard | LandmarkCard, Field(discriminator="task")])


def card_path(model_path: str | Path) -> Path:
    """The card of ``model_path``: the same stem with ``.json``."""
    return Path(model_path).with_suffix(".json")


def sha256_of(path: str | Path) -> str:
    """Lower-case hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _describe(err: ValidationError, path: Path) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(card)"
        lines.append(f"{loc}: {e['msg']}")
    return f"invalid model card {path}: " + "; ".join(lines)


def parse_card(data: object, source: str | Path = "<card>") -> ModelCard:
    """Validate an already-decoded JSON object as a model card.

    Raises InvalidModel naming each bad field and ``source``.
    """
    src = Path(source)
    if isinstance(data, dict) and "format_version" in data \
            and data["format_version"] != CARD_FORMAT_VERSION:
        raise InvalidModel(
            f"invalid model card {src}: format_version {data['format_version']!r} is not "
            f"supported (this library reads version {CARD_FORMAT_VERSION})")
    try:
        return _CARD_ADAPTER.validate_python(data)
    except ValidationError as err:
        raise InvalidModel(_describe(err, src)) from None


def load_card(model_path: str | Path, task: str | None = None,
              check_sha256: bool = True) -> ModelCard:
    """Read and check the card of the ONNX model at ``model_path``.

    Args:
        model_path: the ``.onnx`` file; its card is the same stem with ``.json``.
        task: when given (``depth`` or ``landmarks``), the card must declare it.
        check_sha256: compare the card's ``sha256`` with the model file's bytes.
    Raises:
        InvalidModel: missing model or card, unreadable JSON, invalid fields (each
            named), another task, or a checksum mismatch (both digests named).
    """
    mp = Path(model_path)
    if not mp.is_file():
        raise InvalidModel(f"model file {mp} does not exist")
    cp = card_path(mp)
    if not cp.is_file():
        raise InvalidModel(
            f"model {mp} has no model card: expected {cp} (see docs/model-card.md)")
    try:
        data = json.loads(cp.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InvalidModel(f"model card {cp} is not readable JSON: {err}") from None
    card = parse_card(data, cp)
    if task is not None and card.task != task:
        raise InvalidModel(f"model card {cp} declares task {card.task!r}, expected {task!r}")
    if check_sha256:
        actual = sha256_of(mp)
        if actual.lower() != card.sha256.lower():
            raise InvalidModel(
                f"model {mp} does not match its card {cp}: the file's sha256 is {actual}, "
                f"the card says {card.sha256.lower()} (re-export the card or restore the model)")
    return card
