"""VQA fine-tuning data from labelled cases, the way the paper builds its own.

Per selected labelled frame (:func:`breathvl.vqa.frames.select_frames`): the image
resized to ``image_size`` × ``image_size`` (JPEG), the motion context from the ground
truth, and the answer the model should give, in the answer schema the ``openai``
backend asks for (:class:`breathvl.semantic.answer.Answer`, landmark coordinates in
the pixels of the resized image). Written in the conversation format of InternVL's
fine-tuning scripts (single-image data)::

    OUT/
      images/<case>/<frame:06d>.jpg
      train.jsonl, test.jsonl     one record per frame (below)
      meta_train.json             InternVL meta file: {"breathvl_vqa_train": {"root",
      meta_test.json                "annotation", "data_augment", "max_dynamic_patch",
                                    "repeat_time", "length"}}
      manifest.json               cases, split, counts, prompt version, answer schema

    {"id": "<case>/<frame:06d>", "image": "images/<case>/<frame:06d>.jpg",
     "width": 448, "height": 448,
     "conversations": [{"from": "system", "value": "<prompt system text>"},
                       {"from": "human", "value": "<image>\\n<prompt user text>"},
                       {"from": "gpt", "value": "<Answer JSON>"}],
     "case": "<case>", "frame": i, "motion_context": ["Trachea", "RMB"],
     "degradations": ["motion_blur"]}

The texts are the ``openai`` backend's own (:mod:`breathvl.semantic.prompts`, the
same prompt file and the patient's branch names in tree order), so a model is served
the prompt it was trained on: the system text as a leading ``system`` turn (InternVL
2.5 and later read it in place of the template's default), the user text after
``<image>``. The answer is :func:`breathvl.semantic.answer.answer_from_proposal_fields`
of the labels (coordinates to 0.1 px of the model image, depth to 0.001).

``root`` in the meta files is the absolute path of ``OUT`` (InternVL joins it with
``image``); ``annotation`` is absolute too. The extra keys ``case``, ``frame``,
``motion_context`` and ``degradations`` (the frame's simulated degradations, as in
labels.jsonl) are ignored by InternVL's loader and let a record be traced back (and
a trainer re-render the prompt or the description: :mod:`breathvl.vlm.records`).

The split is by case, never by frame: frames of one procedure are too alike for a
frame split to measure anything. It is deterministic: the case names (folder names,
which must be distinct) sorted, shuffled with ``random.Random(seed)``, and the first
``round(test_fraction · n)`` (at least one when ``test_fraction > 0`` and there are
two cases or more; at most ``n - 1``) go to the test split; or exactly the cases named
in ``test_cases``.
"""

from __future__ import annotations

import base64
import json
import random
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from breathvl import __version__
from breathvl.airway.io import read_centerline
from breathvl.errors import BreathVLError
from breathvl.io.case import Case, FrameLabel, read_case
from breathvl.semantic.answer import (
    MODEL_IMAGE_SIZE,
    MODEL_JPEG_QUALITY,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    Answer,
    answer_from_proposal_fields,
    answer_json_schema,
    encode_frame,
)
from breathvl.semantic.prompts import PromptTemplate, load_prompt
from breathvl.vqa.frames import LabelledFrame, iter_selected, select_frames

FORMAT = "breathvl-vqa"
FORMAT_VERSION = 1
SPLITS = ("train", "test")


class InvalidExport(BreathVLError):
    """Export arguments that cannot be honoured (split, output folder)."""


@dataclass(frozen=True)
class ExportSettings:
    """How to export.

    Attributes:
        every: keep every ``every``-th labelled frame of each case.
        test_fraction: share of the cases in the test split (ignored with test_cases).
        test_cases: names (folder names) of the test cases; ``None`` = by fraction.
        seed: seed of the split shuffle.
        image_size: side of the square model image, px; only
            :data:`~breathvl.semantic.answer.MODEL_IMAGE_SIZE` (what the prompt, the
            answer coordinates and the openai backend use) is accepted.
        jpeg_quality: 1-100.
        prompt: the prompt file (``None``: the packaged default), as the openai
            backend's ``prompt_file`` option.
    """

    every: int = 1
    test_fraction: float = 0.2
    test_cases: tuple[str, ...] | None = None
    seed: int = 0
    image_size: int = MODEL_IMAGE_SIZE
    jpeg_quality: int = MODEL_JPEG_QUALITY
    prompt: str | Path | None = None


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_vqa` wrote: records per split, cases per split, the folder."""

    out: Path
    records: dict[str, int]
    cases: dict[str, list[str]]

    def __str__(self) -> str:
        parts = [f"{s}: {self.records[s]} records from {len(self.cases[s])} case(s)"
                 f"{' (' + ', '.join(self.cases[s]) + ')' if self.cases[s] else ''}"
                 for s in SPLITS]
        return "; ".join(parts) + f" -> {self.out}"


# -- prompt and answer --------------------------------------------------------------
def describe(label: FrameLabel) -> str:
    """A one-sentence scene description from the ground truth (the answer's
    ``description``): branch, depth, lumens in view, degradations."""
    assert label.branch is not None and label.insertion_depth is not None
    names = [lm.name for lm in label.landmarks]
    text = f"In {label.branch} at {label.insertion_depth:.0%} of its length; " + (
        f"lumens of {', '.join(names)} in view" if names else "no branch lumen in view")
    if label.degradations:
        text += f"; degraded by {', '.join(d.replace('_', ' ') for d in label.degradations)}"
    return text + "."


def answer_for(label: FrameLabel, width: int, height: int) -> Answer:
    """The answer for a labelled frame of a ``width`` × ``height`` video (landmarks
    mapped into the model image; :func:`answer_from_proposal_fields` rounds)."""
    if label.branch is None or label.insertion_depth is None:
        raise InvalidExport(f"frame {label.frame} has ground truth but no branch or depth")
    return answer_from_proposal_fields(label.branch, label.insertion_depth, label.landmarks,
                                       describe(label), width, height)


def conversation(prompt: PromptTemplate, frame: LabelledFrame, branch_names: Sequence[str],
                 answer: Answer) -> list[dict[str, str]]:
    """The InternVL conversation of one frame: the prompt's system text (when it has
    one) as a ``system`` turn, the user text after ``<image>``, the answer JSON."""
    turns = [{"from": "system", "value": prompt.system}] if prompt.system else []
    turns.append({"from": "human",
                  "value": "<image>\n" + prompt.user_text(frame.context, branch_names)})
    turns.append({"from": "gpt", "value": answer.model_dump_json()})
    return turns


def model_jpeg(frame: NDArray[np.uint8], quality: int = MODEL_JPEG_QUALITY) -> bytes:
    """(H, W, 3) uint8 RGB -> the JPEG the openai backend sends for this frame (the
    same resizing to 448×448 and encoding: :func:`~breathvl.semantic.answer.encode_frame`,
    whose ``data:`` URL is decoded here)."""
    url = encode_frame(frame, quality)
    return base64.b64decode(url.split(",", 1)[1])


def record(case_name: str, frame: LabelledFrame, turns: list[dict[str, str]],
           image_size: int = MODEL_IMAGE_SIZE) -> dict[str, Any]:
    """One JSONL record (format in the module docstring)."""
    stem = f"{frame.index:06d}"
    return {
        "id": f"{case_name}/{stem}",
        "image": f"images/{case_name}/{stem}.jpg",
        "width": image_size, "height": image_size,
        "conversations": turns,
        "case": case_name, "frame": frame.index,
        "motion_context": list(frame.context.branches),
        "degradations": list(frame.label.degradations),
    }


def check_label_names(source: str | Path, frames: Sequence[LabelledFrame],
                      branch_names: Sequence[str]) -> None:
    """Every branch and landmark name of ``frames`` is in the case's tree (else the
    answer would be outside the schema's enum).

    Raises:
        InvalidExport: naming the first frame and name that are not.
    """
    known = set(branch_names)
    for f in frames:
        for name in [f.label.branch, *(lm.name for lm in f.label.landmarks)]:
            if name is not None and name not in known:
                raise InvalidExport(f"{source}: labels.jsonl frame {f.index} names "
                                    f"{name!r}, which centerline.json does not have")


# -- split ---------------------------------------------------------------------------
def split_cases(names: Sequence[str], test_fraction: float = 0.2,
                test_cases: Sequence[str] | None = None, seed: int = 0) -> dict[str, str]:
    """``{case name: "train" | "test"}``, by case (rule in the module docstring).

    Raises:
        InvalidExport: repeated names, a fraction outside [0, 1], test case names
            that are not among ``names``.
    """
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if list(names).count(n) > 1})
        raise InvalidExport(f"case folder names must be distinct (they name the records "
                            f"and image folders); repeated: {', '.join(dup)}")
    if test_cases is not None:
        unknown = [n for n in test_cases if n not in names]
        if unknown:
            raise InvalidExport(f"--test-cases names {', '.join(unknown)} not among the "
                                f"cases ({', '.join(names)})")
        test = set(test_cases)
    else:
        if not 0.0 <= test_fraction <= 1.0:
            raise InvalidExport(f"--test-fraction must be in [0, 1], got {test_fraction}")
        n = len(names)
        k = round(test_fraction * n)
        if test_fraction > 0 and n >= 2:
            k = min(max(k, 1), n - 1)
        order = sorted(names)
        random.Random(seed).shuffle(order)
        test = set(order[:k])
    return {n: "test" if n in test else "train" for n in names}


# -- the export -----------------------------------------------------------------------
def _prepare_out(out: Path) -> None:
    """Create ``out``; clear a previous export there; refuse any other non-empty folder."""
    if out.exists() and not out.is_dir():
        raise InvalidExport(f"--out {out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not (out / "manifest.json").is_file():
            raise InvalidExport(f"--out {out} is not empty and holds no previous export "
                                "(manifest.json); choose an empty or new folder")
        shutil.rmtree(out / "images", ignore_errors=True)
        for name in ("train.jsonl", "test.jsonl", "meta_train.json", "meta_test.json",
                     "manifest.json"):
            (out / name).unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)


def _meta(out: Path, split: str, length: int) -> dict[str, Any]:
    return {f"breathvl_vqa_{split}": {
        "root": str(out.resolve()) + "/", "annotation": str((out / f"{split}.jsonl").resolve()),
        "data_augment": False, "max_dynamic_patch": 1, "repeat_time": 1, "length": length}}


def export_vqa(case_dirs: Sequence[str | Path], out_dir: str | Path,
               settings: ExportSettings | None = None, progress: bool = False) -> ExportSummary:
    """Write the VQA data set of ``case_dirs`` into ``out_dir`` (layout in the module
    docstring) and return what was written.

    Every case is read and checked (labels, at least one labelled frame) before
    anything is written.

    Raises:
        InvalidCase: a folder that is not a case, a case without labelled frames, a
            video shorter than its labels.
        InvalidAirwayMap: an unreadable centerline.json.
        InvalidExport: see :func:`split_cases` and the output folder rules.
    """
    s = settings or ExportSettings()
    if s.image_size != MODEL_IMAGE_SIZE:
        raise InvalidExport(
            f"--image-size {s.image_size}: only {MODEL_IMAGE_SIZE} is supported (the size "
            "the prompt, the answer coordinates and the openai backend use)")
    if not 1 <= s.jpeg_quality <= 100:
        raise InvalidExport(f"JPEG quality must be in [1, 100], got {s.jpeg_quality}")
    prompt = load_prompt(s.prompt)
    out = Path(out_dir)
    cases: list[Case] = [read_case(d) for d in case_dirs]
    names = [c.path.resolve().name for c in cases]
    split = split_cases(names, s.test_fraction, s.test_cases, s.seed)
    selected = {n: select_frames(c, s.every) for n, c in zip(names, cases, strict=True)}
    branches = {n: read_centerline(c.path / "centerline.json").names
                for n, c in zip(names, cases, strict=True)}
    for name, case in zip(names, cases, strict=True):
        check_label_names(case.path, selected[name], branches[name])
    _prepare_out(out)

    bar = None
    if progress:
        from breathvl.progress import progress_bar

        bar = progress_bar(desc="vqa export", unit="frame",
                           total=sum(map(len, selected.values())))
    files = {sp: open(out / f"{sp}.jsonl", "w") for sp in SPLITS}  # noqa: SIM115
    counts = {sp: 0 for sp in SPLITS}
    per_case: list[dict[str, Any]] = []
    try:
        for name, case in zip(names, cases, strict=True):
            w, h = case.intrinsics.width, case.intrinsics.height
            img_dir = out / "images" / name
            img_dir.mkdir(parents=True, exist_ok=True)
            n = 0
            for frame, image in iter_selected(case, selected[name]):
                turns = conversation(prompt, frame, branches[name], answer_for(frame.label, w, h))
                rec = record(name, frame, turns, s.image_size)
                (out / rec["image"]).write_bytes(model_jpeg(image, s.jpeg_quality))
                files[split[name]].write(json.dumps(rec, ensure_ascii=False) + "\n")
                n += 1
                if bar is not None:
                    bar.update(1)
            counts[split[name]] += n
            per_case.append({"name": name, "path": str(case.path), "split": split[name],
                             "frames": len(case.labels),
                             "labelled_frames": sum(1 for lab in case.labels if lab.has_gt),
                             "records": n, "width": w, "height": h,
                             "branches": len(branches[name])})
    finally:
        for f in files.values():
            f.close()
        if bar is not None:
            bar.close()

    for sp in SPLITS:
        (out / f"meta_{sp}.json").write_text(json.dumps(_meta(out, sp, counts[sp]), indent=2)
                                             + "\n")
    all_branches = sorted({b for names_ in branches.values() for b in names_})
    cases_by_split = {sp: [n for n in names if split[n] == sp] for sp in SPLITS}
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "generator": f"breathvl {__version__}",
        "prompt_version": prompt.version, "prompt_source": prompt.source,
        "answer_schema_name": SCHEMA_NAME, "answer_schema_version": SCHEMA_VERSION,
        "image_size": s.image_size, "jpeg_quality": s.jpeg_quality, "every": s.every,
        "split": {"by": "case", "seed": s.seed,
                  "test_fraction": None if s.test_cases is not None else s.test_fraction,
                  "test_cases": list(s.test_cases) if s.test_cases is not None else None},
        "counts": {sp: {"cases": len(cases_by_split[sp]), "records": counts[sp]}
                   for sp in SPLITS},
        "cases": per_case,
        "motion_context": "ground truth: MotionHistory (last 3 distinct branches, a branch "
                          "enters after 2 consecutive frames) over the frames before",
        "answer_schema": answer_json_schema(all_branches),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2, ensure_ascii=False)
                                       + "\n")
    return ExportSummary(out, counts, cases_by_split)
