"""The phantom cases the shipped VLM is trained and measured on, kept apart from
every other set.

Training: phantoms of seeds :data:`TRAIN_SEEDS`, the degradation levels in turn
(``default``, ``heavy``, ``none``), the scope look in turn ``varied`` (a per-case
scope look: field-of-view mask, vignetting, colour, highlights, films, blur, JPEG;
:mod:`breathvl.sim.scope_variation`) and ``renderer``, so that the model learns
neither the renderer's look nor one scope's. Evaluation: phantoms of seeds
:data:`EVAL_SEEDS`, as rendered, default degradations, 200 frames (the issue's
"unseen 200-frame phantom").

Neither set shares a seed with the tracking bench (``bench/case_sets.py``: tuning
101-120, 151-155, 171; held-out 201-220, 251-255, 271-275) nor with the perception
models' cases (:func:`breathvl.training.cases.default_plan`: 1000-1035, 2001-2004
and the real-map cases 300-420): :func:`check_plan` refuses a plan that does.
"""

from __future__ import annotations

from dataclasses import dataclass

from breathvl.errors import BreathVLError
from breathvl.training.cases import DEGRADATION_CYCLE, CaseSpec

TRAIN_SEEDS = range(3000, 3048)
"""Seeds of the training phantoms."""
EVAL_SEEDS = range(3900, 3905)
"""Seeds of the unseen evaluation phantoms."""
RESERVED_SEEDS = (range(101, 121), range(151, 156), range(171, 172), range(201, 221),
                  range(251, 256), range(271, 276), range(300, 421), range(1000, 1036),
                  range(2001, 2005))
"""Seeds of other sets: the tracking bench's tuning and held-out cases (whose
real-map cases 171 and 271-275 use these seeds too), the perception models'
training and evaluation cases."""
TRAIN_FRAMES = 160
EVAL_FRAMES = 200
FPS = 5.0
"""Frame rate of every case: a low rate spreads the frames over more of the airway
(the trajectory moves at real speeds), so a case visits more branches."""


class InvalidPlan(BreathVLError):
    """A plan that would train on, or measure on, a case of another set."""


@dataclass(frozen=True)
class VlmPlan:
    """The training and evaluation cases (phantoms, disjoint seeds)."""

    train: tuple[CaseSpec, ...]
    eval: tuple[CaseSpec, ...]


def default_plan(train_seeds: range = TRAIN_SEEDS, eval_seeds: range = EVAL_SEEDS,
                 frames: int = TRAIN_FRAMES, eval_frames: int = EVAL_FRAMES) -> VlmPlan:
    """The plan ``make vlm`` uses (module docstring), checked by :func:`check_plan`."""
    train = tuple(
        CaseSpec(f"phantom-{s}", s, frames, FPS, DEGRADATION_CYCLE[i % 3],
                 scope=("varied", "renderer")[i % 2], depth=False)
        for i, s in enumerate(train_seeds))
    evals = tuple(CaseSpec(f"phantom-{s}", s, eval_frames, FPS, "default", depth=False)
                  for s in eval_seeds)
    return check_plan(VlmPlan(train, evals))


def check_plan(plan: VlmPlan) -> VlmPlan:
    """``plan`` when its training and evaluation seeds are disjoint and none is a
    seed of :data:`RESERVED_SEEDS`; raises InvalidPlan naming the seeds otherwise."""
    train = {s.seed for s in plan.train}
    evals = {s.seed for s in plan.eval}
    if both := sorted(train & evals):
        raise InvalidPlan(f"seeds {both} are both training and evaluation cases")
    reserved = sorted(s for s in train | evals if any(s in r for r in RESERVED_SEEDS))
    if reserved:
        raise InvalidPlan(f"seeds {reserved} belong to the tracking bench's or the perception "
                          "models' cases (bench/case_sets.py, breathvl.training.cases); "
                          "choose others")
    if any(s.source is not None for s in (*plan.train, *plan.eval)):
        raise InvalidPlan("the VLM plan holds phantoms only")
    return plan
