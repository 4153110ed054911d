"""What the vision-language model answers for one frame (BREA-VL's three tasks, SPEC.md).

One schema for both directions: the ``openai`` backend asks the model for it (as a
JSON schema in ``response_format``) and parses its answer with :class:`Answer`;
``breathvl vqa export`` writes the ground truth of labelled frames in it, so the
fine-tuned model learns to answer exactly what the backend reads.

The answer, a JSON object::

    {"landmarks": [{"name": "RUL", "x": 120.5, "y": 88.0}, ...],
     "branch": "RMB", "insertion_depth": 0.42, "description": "..."}

``x``, ``y`` are pixels of the :data:`MODEL_IMAGE_SIZE` × :data:`MODEL_IMAGE_SIZE`
image the model sees (the frame resized, aspect ratio not kept), corner origin
(the top-left pixel's corner is (0, 0), as everywhere in the project);
:func:`to_model_coords` / :func:`from_model_coords` map them to and from the frame's
pixels. ``branch`` and landmark names are SPEC.md names of the patient's own tree
(:func:`answer_json_schema` makes them an ``enum``). ``insertion_depth`` is the
normalized arclength ``p`` along ``branch``, in [0, 1].

:class:`Answer` itself checks types and required keys only: names, ranges and
coordinates are checked against the patient's tree and the image by the backend,
which can then say *which* check failed (unknown branch, depth out of range) rather
than only that the answer is off-schema: :func:`parse_answer` does those checks and
maps the answer to frame pixels (a :class:`ParsedAnswer`, or a :class:`Rejection`
naming the failed check); :func:`branch_confidence` reads the model's confidence in
its branch from the server's logprobs.

The image itself is :func:`encode_frame`: the frame resized to the square model
image and JPEG-encoded as a ``data:`` URL, as the ``openai`` backend sends it and
``breathvl vqa export`` writes it for fine-tuning.
"""

from __future__ import annotations

import base64
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from breathvl.perception.base import NamedPoint
from breathvl.semantic.proposal import ProposedLandmark

MODEL_IMAGE_SIZE = 448
"""Side of the square image the model sees, px (InternVL3.5's input, the paper's 448×448)."""

MODEL_JPEG_QUALITY = 90
"""JPEG quality of the model's image by default (the openai backend's
``BREATHVL_VLM_JPEG_QUALITY`` default, and the VQA export's)."""

SCHEMA_NAME = "brea_vl_answer"
"""``response_format.json_schema.name`` of the answer (letters, digits, ``_`` and ``-``
only, as OpenAI requires)."""

SCHEMA_VERSION = 1
"""Version of the answer's fields; a prompt file names the version it was written for."""

MAX_DESCRIPTION_CHARS = 400
"""The model's description is cut to this length."""


class AnswerLandmark(BaseModel):
    """A branch lumen the model sees: its name and where, in model-image pixels."""

    model_config = ConfigDict(extra="forbid")
    name: str
    x: float
    y: float


class Answer(BaseModel):
    """The model's answer for one frame (see the module docstring for units)."""

    model_config = ConfigDict(extra="forbid")
    landmarks: list[AnswerLandmark] = Field(default_factory=list)
    branch: str
    insertion_depth: float
    description: str = ""


def answer_json_schema(branch_names: Sequence[str]) -> dict[str, Any]:
    """The JSON schema of :class:`Answer` for one patient: ``branch`` and every
    landmark ``name`` are an ``enum`` of ``branch_names`` (the patient's tree).

    The schema keeps to the subset that OpenAI's strict structured outputs and
    vLLM's guided-decoding backends (xgrammar, guidance) all accept: every property
    required, ``additionalProperties: false``, no ``$ref``, no numeric bounds (the
    ranges are in the prompt and in the field descriptions; the backend clamps and
    flags a depth outside [0, 1]).
    """
    names = list(dict.fromkeys(str(n) for n in branch_names))
    if not names:
        raise ValueError("the answer schema needs at least one branch name")
    side = MODEL_IMAGE_SIZE
    return {
        "type": "object",
        "properties": {
            "landmarks": {
                "type": "array",
                "description": "branch lumens visible in the image",
                "items": {
                    "type": "object",
                    "properties": {
                        "name": {"type": "string", "enum": names},
                        "x": {"type": "number",
                              "description": f"lumen centre, px from the left edge (0-{side})"},
                        "y": {"type": "number",
                              "description": f"lumen centre, px from the top edge (0-{side})"},
                    },
                    "required": ["name", "x", "y"],
                    "additionalProperties": False,
                },
            },
            "branch": {"type": "string", "enum": names,
                       "description": "the branch the scope is in"},
            "insertion_depth": {"type": "number",
                                "description": "normalized depth along the branch, 0 (start) "
                                               "to 1 (end)"},
            "description": {"type": "string", "description": "a short scene description"},
        },
        "required": ["landmarks", "branch", "insertion_depth", "description"],
        "additionalProperties": False,
    }


def to_model_coords(x: float, y: float, frame_w: int, frame_h: int) -> tuple[float, float]:
    """Frame pixels (corner origin) -> pixels of the model's square image."""
    if frame_w <= 0 or frame_h <= 0:
        raise ValueError(f"frame size must be positive, got {frame_w}x{frame_h}")
    return (float(x) * MODEL_IMAGE_SIZE / frame_w, float(y) * MODEL_IMAGE_SIZE / frame_h)


def from_model_coords(x: float, y: float, frame_w: int, frame_h: int) -> tuple[float, float]:
    """Pixels of the model's square image -> frame pixels (corner origin)."""
    if frame_w <= 0 or frame_h <= 0:
        raise ValueError(f"frame size must be positive, got {frame_w}x{frame_h}")
    return (float(x) * frame_w / MODEL_IMAGE_SIZE, float(y) * frame_h / MODEL_IMAGE_SIZE)


def answer_from_proposal_fields(branch: str, insertion_depth: float,
                                landmarks: Iterable[NamedPoint | tuple[str, float, float]],
                                description: str, frame_w: int, frame_h: int) -> Answer:
    """The answer a model should give for a frame whose fields are known in *frame*
    pixels (ground-truth labels, a proposal): landmarks mapped to model-image pixels,
    coordinates rounded to 0.1 px and the depth to 0.001 (a training target needs no
    more digits).

    ``landmarks`` are objects with ``name``, ``x``, ``y`` (``ProposedLandmark``,
    ``LandmarkModel``) or ``(name, x, y)`` tuples.
    """
    out = []
    for lm in landmarks:
        name, x, y = lm if isinstance(lm, tuple) else (lm.name, lm.x, lm.y)
        mx, my = to_model_coords(x, y, frame_w, frame_h)
        out.append(AnswerLandmark(name=str(name), x=round(mx, 1), y=round(my, 1)))
    return Answer(landmarks=out, branch=branch, insertion_depth=round(float(insertion_depth), 3),
                  description=description)


# ---- the image the model sees -----------------------------------------------------
def encode_frame(frame: NDArray[np.uint8], quality: int = MODEL_JPEG_QUALITY) -> str:
    """(H, W, 3) uint8 RGB -> ``data:image/jpeg;base64,...`` of the frame resized to
    MODEL_IMAGE_SIZE × MODEL_IMAGE_SIZE (area interpolation)."""
    side = MODEL_IMAGE_SIZE
    interp = cv2.INTER_AREA if min(frame.shape[:2]) >= side else cv2.INTER_LINEAR
    small = cv2.resize(frame, (side, side), interpolation=interp)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR),
                            [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise RuntimeError("JPEG encoding failed")
    return "data:image/jpeg;base64," + base64.b64encode(jpeg.tobytes()).decode("ascii")


# ---- checking an answer ------------------------------------------------------------
@dataclass(frozen=True)
class ParsedAnswer:
    """A valid answer, in frame pixels.

    Attributes:
        branch: in the tree.
        insertion_depth: clamped to [0, 1].
        raw_depth: the depth as answered.
        landmarks: kept landmarks, frame pixels.
        dropped: landmarks dropped by cause (``unknown_name``, ``outside_image``).
        description: the model's description (cut), with a note when the depth was
            clamped or landmarks were dropped.
    """

    branch: str
    insertion_depth: float
    raw_depth: float
    landmarks: tuple[ProposedLandmark, ...]
    dropped: dict[str, int]
    description: str

    @property
    def depth_clamped(self) -> bool:
        return self.raw_depth != self.insertion_depth


@dataclass(frozen=True)
class Rejection:
    """An answer that cannot be used: ``reason`` is a rejection reason of the
    ``openai`` backend (``empty_answer``, ``malformed_json``, ``off_schema``,
    ``unknown_branch``), ``detail`` says more, in one line."""

    reason: str
    detail: str


def _no_constants(name: str) -> float:
    raise ValueError(f"{name} is not JSON")


def parse_answer(content: str | None, branch_names: frozenset[str] | set[str],
                 frame_w: int, frame_h: int) -> ParsedAnswer | Rejection:
    """Validate the model's ``content`` against the answer schema and the tree and map
    it to frame pixels.

    Landmark coordinates are mapped back to frame pixels (``frame_w`` × ``frame_h``);
    landmarks with a name outside ``branch_names`` or outside the model image are
    dropped (and counted); a branch outside ``branch_names`` rejects the answer; an
    insertion depth outside [0, 1] is clamped and noted in the description, which
    is cut to :data:`MAX_DESCRIPTION_CHARS`.
    """
    if content is None or not content.strip():
        return Rejection("empty_answer", "the model answered nothing")
    try:
        doc = json.loads(content, parse_constant=_no_constants)
    except (json.JSONDecodeError, ValueError) as e:
        return Rejection("malformed_json", f"the answer is not JSON ({e})")
    try:
        answer = Answer.model_validate(doc)
    except ValidationError as e:
        where = ", ".join(".".join(str(p) for p in err["loc"]) or "answer"
                          for err in e.errors()[:3])
        return Rejection("off_schema", f"the answer does not fit the schema ({where})")
    if answer.branch not in branch_names:
        return Rejection("unknown_branch", f"the model answered branch {answer.branch[:40]!r}, "
                         "which this patient's tree does not have")
    if not math.isfinite(answer.insertion_depth):  # pydantic accepts 1e999 as inf
        return Rejection("off_schema", "the insertion depth is not a finite number")
    depth = min(1.0, max(0.0, answer.insertion_depth))
    kept: list[ProposedLandmark] = []
    dropped = {"unknown_name": 0, "outside_image": 0}
    side = float(MODEL_IMAGE_SIZE)
    for lm in answer.landmarks:
        if lm.name not in branch_names:
            dropped["unknown_name"] += 1
        elif not (0.0 <= lm.x <= side and 0.0 <= lm.y <= side):
            dropped["outside_image"] += 1
        else:
            x, y = from_model_coords(lm.x, lm.y, frame_w, frame_h)
            kept.append(ProposedLandmark(lm.name, x, y))
    description = " ".join(answer.description.split())[:MAX_DESCRIPTION_CHARS]
    notes = []
    if depth != answer.insertion_depth:
        notes.append(f"insertion_depth {answer.insertion_depth:g} was outside [0, 1], "
                     f"clamped to {depth:g}")
    if sum(dropped.values()):
        notes.append(f"dropped {dropped['unknown_name']} landmarks with unknown names and "
                     f"{dropped['outside_image']} outside the image")
    if notes:
        description = (description + " " if description else "") + f"[{'; '.join(notes)}]"
    return ParsedAnswer(answer.branch, depth, answer.insertion_depth, tuple(kept), dropped,
                        description)


_BRANCH_VALUE = re.compile(r'"branch"\s*:\s*"((?:[^"\\]|\\.)*)"')


def branch_confidence(content: str, logprobs: Mapping[str, Any] | None) -> float | None:
    """``exp(Σ logprob)`` over the tokens that spell the ``branch`` value in
    ``content``, from an OpenAI ``choices[0].logprobs`` (``{"content": [{"token",
    "logprob"}, ...]}``); None when there are none or they do not spell ``content``."""
    if not logprobs or not isinstance(logprobs.get("content"), list):
        return None
    tokens = logprobs["content"]
    try:
        pieces = [str(t["token"]) for t in tokens]
        values = [float(t["logprob"]) for t in tokens]
    except (KeyError, TypeError, ValueError):
        return None
    if "".join(pieces) != content:
        return None
    m = _BRANCH_VALUE.search(content)
    if m is None:
        return None
    start, end = m.span(1)
    total, pos = 0.0, 0
    for piece, lp in zip(pieces, values, strict=True):
        if pos < end and pos + len(piece) > start:
            total += lp if math.isfinite(lp) else -math.inf
        pos += len(piece)
    return float(math.exp(total)) if total > -math.inf else 0.0
