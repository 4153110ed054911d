"""The case plan of make models: held-out cases are never trained on."""

from __future__ import annotations

from breathvl.airway.real_sources import map_build_arguments
from breathvl.training.cases import DEGRADATION_CYCLE, default_plan


def test_train_and_eval_share_no_phantom_seed_no_real_source_and_no_name() -> None:
    plan = default_plan()
    train_seeds = {c.seed for c in plan.train if c.source is None}
    eval_seeds = {c.seed for c in plan.eval if c.source is None}
    assert train_seeds and eval_seeds and not train_seeds & eval_seeds
    train_real = {c.source for c in plan.train if c.source is not None}
    eval_real = {c.source for c in plan.eval if c.source is not None}
    assert train_real and eval_real and not train_real & eval_real
    assert train_real | eval_real <= set(map_build_arguments())
    names = [c.name for c in plan.train + plan.eval]
    assert len(names) == len(set(names))


def test_every_degradation_level_is_trained_on_and_real_can_be_left_out() -> None:
    plan = default_plan()
    assert {c.degradations for c in plan.train} == set(DEGRADATION_CYCLE)
    phantoms_only = default_plan(real=False)
    assert all(c.source is None for c in phantoms_only.train + phantoms_only.eval)


def test_only_permissively_licensed_real_data_is_trained_on() -> None:
    from breathvl.airway.real_sources import may_ship_derivatives

    assert all(may_ship_derivatives(c.source) for c in default_plan().train if c.source)
    assert not may_ship_derivatives("lidc-patient1")   # CC BY-NC-SA 4.0
    assert not may_ship_derivatives("ai-copilot")      # unclear
    assert not may_ship_derivatives("unknown-source")
