"""Training samples from ``breathvl vqa export`` records: what the model is asked (the
``openai`` backend's own messages) and the answer it learns to give.

A sample is one export record (:mod:`breathvl.vqa.export`): the 448×448 JPEG the
backend would send, the prompt's system text, the user text (the three tasks, the
motion-context sentence and the patient's branch names) and the answer. The user
text is the record's own; :func:`without_context` swaps its motion-context sentence
for the "unknown" one (:func:`~breathvl.semantic.prompts.context_sentence` of no
context), which is what the backend sends when it has none, so one model learns both
modes of ``breathvl vqa eval``.

**The answer a small model learns** (:func:`compact_answer`) is the backend's JSON
(:class:`~breathvl.semantic.answer.Answer`, parsed and checked by
:func:`~breathvl.semantic.answer.parse_answer`) in a fixed, short form:

- the keys in the order ``branch``, ``insertion_depth``, ``landmarks``,
  ``description``: the branch is decided first, from the image and the context, not
  after the landmarks the model has just written;
- no spaces; the insertion depth to :data:`DEPTH_STEP` (one decimal: 11 values, a
  depth error of at most 0.05 against a typical error of 0.1 to 0.2); landmark
  coordinates to :data:`COORD_STEP` px of the 448-px model image, as integers (29
  values; a landmark hit is within 0.1·min(H, W) of the frame, 45 px of the model
  image, and the rounding moves a point by at most 8 px);
- the description names only what the other fields do not: the frame's
  degradations (``"motion blur, bubbles"``) or :data:`CLEAR_VIEW`.

It is what the backend parses: :func:`compact_answer` output validates as an
:class:`Answer` (a unit test checks it through ``parse_answer``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from breathvl.errors import BreathVLError
from breathvl.semantic.answer import MODEL_IMAGE_SIZE, Answer
from breathvl.semantic.context import MotionContext
from breathvl.semantic.prompts import PromptTemplate, context_sentence

DEPTH_STEP = 0.1
"""The insertion depth of a training answer is rounded to this step."""
COORD_STEP = 16
"""Landmark coordinates of a training answer are rounded to this many px (of the
448-px model image)."""
CLEAR_VIEW = "clear view"
"""The description of a frame without simulated degradations."""
IMAGE_MARK = "<image>\n"
"""How an export's human turn starts (InternVL's image placeholder)."""


class InvalidRecords(BreathVLError):
    """An export folder or record that cannot be trained on."""


@dataclass(frozen=True)
class VqaSample:
    """One training sample.

    Attributes:
        id: the record's ``<case>/<frame:06d>``.
        image: the 448×448 JPEG the backend would send for the frame.
        system: the prompt's system text ("" = none).
        user: the user text (motion context and branch names in it).
        answer: the answer text the model learns (:func:`compact_answer`).
        context: the motion context in ``user`` (oldest first; () = unknown).
        case, frame: where the record came from.
    """

    id: str
    image: Path
    system: str
    user: str
    answer: str
    context: tuple[str, ...]
    case: str
    frame: int

    def messages(self) -> list[dict[str, Any]]:
        """The chat messages of the sample as a processor's chat template takes them
        (the system text, then the image and the user text in one user turn): what
        ``transformers serve`` makes of the backend's ``image_url`` request."""
        out: list[dict[str, Any]] = []
        if self.system:
            out.append({"role": "system", "content": [{"type": "text", "text": self.system}]})
        out.append({"role": "user", "content": [{"type": "image"},
                                                {"type": "text", "text": self.user}]})
        return out


def _step(value: float, step: float) -> float:
    return round(round(value / step) * step, 6)


def describe_degradations(degradations: Iterable[str]) -> str:
    """The short description: the degradations' names in words, or CLEAR_VIEW."""
    names = [d.replace("_", " ") for d in degradations]
    return ", ".join(names) if names else CLEAR_VIEW


def compact_answer(answer: Answer, degradations: Sequence[str] | None = None) -> str:
    """``answer`` in the short form of the module docstring (``degradations`` None:
    the answer's own description is kept)."""
    depth = min(1.0, max(0.0, _step(answer.insertion_depth, DEPTH_STEP)))
    side = MODEL_IMAGE_SIZE

    def coord(v: float) -> int:
        return int(min(side, max(0, COORD_STEP * round(v / COORD_STEP))))

    landmarks = ",".join(
        f'{{"name":{json.dumps(lm.name)},"x":{coord(lm.x)},"y":{coord(lm.y)}}}'
        for lm in answer.landmarks)
    description = (describe_degradations(degradations) if degradations is not None
                   else answer.description)
    return (f'{{"branch":{json.dumps(answer.branch)},"insertion_depth":{depth:.1f},'
            f'"landmarks":[{landmarks}],"description":{json.dumps(description)}}}')


def without_context(sample: VqaSample) -> VqaSample:
    """``sample`` as the backend asks without a motion context.

    Raises:
        InvalidRecords: the user text does not hold the sample's context sentence
            exactly once (a prompt file other than the one the text came from).
    """
    if not sample.context:
        return sample
    have = context_sentence(MotionContext(sample.context))
    if sample.user.count(have) != 1:
        raise InvalidRecords(f"record {sample.id}: its user text does not hold its motion "
                             f"context sentence {have!r} once")
    return replace(sample, user=sample.user.replace(have, context_sentence(None)), context=())


_SENTINEL = "\x00"


def branch_list(sample: VqaSample, prompt: PromptTemplate) -> list[str] | None:
    """The patient's branch names as ``sample``'s user text lists them, read with the
    prompt file the text was written from; None when the text is not that prompt's
    (then it cannot be re-rendered)."""
    template = prompt.user_text(MotionContext(sample.context), [_SENTINEL])
    head, _, tail = template.partition(_SENTINEL)
    if not (sample.user.startswith(head) and sample.user.endswith(tail)):
        return None
    listed = sample.user[len(head):len(sample.user) - len(tail)]
    names = listed.split(", ")
    if prompt.user_text(MotionContext(sample.context), names) != sample.user:
        return None
    return names


def with_fewer_branches(sample: VqaSample, prompt: PromptTemplate, rng: Any,
                        keep: tuple[float, float] = (0.5, 0.9)) -> VqaSample | None:
    """``sample`` asked with a shorter branch list: a random share in ``keep`` of the
    names, in their order, always with the motion context's and the answer's names.
    The answer does not change. None when the list cannot be read
    (:func:`branch_list`).

    Why: the list comes between the motion context and the answer, so its length
    sets how far back the context is; a model trained on few lists learns to copy the
    context's last branch from a distance, not from the arrow before it, and picks
    another of the context's branches on a tree whose list is longer or shorter
    (measured: on one unseen phantom the first instead of the last, every frame)."""
    names = branch_list(sample, prompt)
    if names is None:
        return None
    answer = json.loads(sample.answer)
    needed = {*sample.context, str(answer.get("branch")),
              *(str(lm.get("name")) for lm in answer.get("landmarks", []))}
    share = float(rng.uniform(*keep))
    kept = [n for n in names if n in needed or rng.random() < share]
    return replace(sample, user=prompt.user_text(MotionContext(sample.context), kept))


def with_other_context(sample: VqaSample, context: Sequence[str],
                       prompt: PromptTemplate) -> VqaSample | None:
    """``sample`` asked with another motion ``context`` (oldest first), its branch
    list and its answer unchanged; None when the list cannot be read
    (:func:`branch_list`)."""
    names = branch_list(sample, prompt)
    if names is None:
        return None
    ctx = tuple(str(b) for b in context)
    return replace(sample, user=prompt.user_text(MotionContext(ctx), names), context=ctx)


def answer_branch(sample: VqaSample) -> str:
    """The ``branch`` of ``sample``'s answer."""
    return str(json.loads(sample.answer).get("branch"))


def misleading_contexts(samples: Sequence[VqaSample], rng: Any) -> list[tuple[str, ...] | None]:
    """For every sample, the motion context of another sample of the same case whose
    last branch is neither the sample's answer nor its own context's last branch:
    the context a tracker that is somewhere else in the same tree would send. None
    for a sample without a context, or when its case has no such other context.

    Why: an exported context is the ground truth's, so a model trained on those alone
    learns that the context is always right and repeats it; in the tracker the
    context is the tracker's own estimate, and a wrong one was then repeated for
    hundreds of frames while the image showed another airway."""
    by_case: dict[str, list[tuple[str, ...]]] = {}
    for s in samples:
        if s.context:
            by_case.setdefault(s.case, []).append(s.context)
    out: list[tuple[str, ...] | None] = []
    for s in samples:
        if not s.context:
            out.append(None)
            continue
        truth = answer_branch(s)
        others = [c for c in by_case.get(s.case, ()) if c[-1] not in (truth, s.context[-1])]
        out.append(others[int(rng.integers(len(others)))] if others else None)
    return out


def _turns(rec: dict[str, Any], where: str) -> tuple[str, str, str]:
    turns = rec.get("conversations")
    if not isinstance(turns, list) or not turns:
        raise InvalidRecords(f"{where}: no conversations")
    by_role: dict[str, str] = {}
    for t in turns:
        if not isinstance(t, dict) or not isinstance(t.get("value"), str):
            raise InvalidRecords(f"{where}: a conversation turn is not {{from, value}}")
        by_role[str(t.get("from"))] = t["value"]
    human, gpt = by_role.get("human"), by_role.get("gpt")
    if human is None or gpt is None:
        raise InvalidRecords(f"{where}: needs a human and a gpt turn")
    if not human.startswith(IMAGE_MARK):
        raise InvalidRecords(f"{where}: the human turn does not start with {IMAGE_MARK!r}")
    return by_role.get("system", ""), human[len(IMAGE_MARK):], gpt


def read_export(export_dir: str | Path, split: str = "train",
                compact: bool = True) -> list[VqaSample]:
    """The samples of one split of a ``breathvl vqa export`` folder.

    Args:
        compact: the answer in :func:`compact_answer` form (the description from the
            record's ``degradations``); False: the record's answer JSON as it is.
    Raises:
        InvalidRecords: no such split file, a record that is not an export record, an
            answer that is not the backend's schema, a missing image.
    """
    root = Path(export_dir)
    path = root / f"{split}.jsonl"
    if not (root / "manifest.json").is_file() or not path.is_file():
        raise InvalidRecords(f"{root} is not a `breathvl vqa export` folder with a {split} "
                             f"split (manifest.json, {split}.jsonl)")
    out: list[VqaSample] = []
    with path.open(encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{path}:{n}"
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                raise InvalidRecords(f"{where}: not JSON ({e})") from None
            system, user, gpt = _turns(rec, where)
            try:
                answer = Answer.model_validate_json(gpt)
            except ValueError:
                raise InvalidRecords(f"{where}: the answer is not the backend's answer "
                                     "schema") from None
            if not math.isfinite(answer.insertion_depth):
                raise InvalidRecords(f"{where}: the insertion depth is not finite")
            image = root / str(rec.get("image", ""))
            if not image.is_file():
                raise InvalidRecords(f"{where}: image {image} is missing")
            degradations = rec.get("degradations")
            text = (compact_answer(answer, degradations if isinstance(degradations, list)
                                   else None) if compact else gpt)
            out.append(VqaSample(
                id=str(rec.get("id", where)), image=image, system=system, user=user,
                answer=text, context=tuple(str(b) for b in rec.get("motion_context", [])),
                case=str(rec.get("case", "")), frame=int(rec.get("frame", -1))))
    if not out:
        raise InvalidRecords(f"{path} holds no records")
    return out
