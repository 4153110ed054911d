"""The place belief (breathvl.tracking.belief) on the Y airway of tests/conftest.py.

Places on the Y tree at the default 2 mm spacing: the trachea (40 mm) has
ceil(40 / 2) + 1 = 21 places, arclength 0, 2, ..., 40 mm from (0, 0, 40) down to the
carina; each main bronchus (25 mm) has ceil(25 / 2) + 1 = 14 places, 25 / 13 =
1.923 mm apart, from the carina to (+-15, 0, -20). 49 places in all.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import truncnorm

from breathvl.airway.tree import CenterlineTree
from breathvl.semantic.proposal import SemanticProposal
from breathvl.tracking.belief import BeliefSettings, PlaceBelief

RMB_END = np.array([15.0, 0.0, -20.0])
LMB_END = np.array([-15.0, 0.0, -20.0])
TRACHEA_TOP = np.array([0.0, 0.0, 40.0])


def _proposal(branch: str | None, confidence: float, insertion_depth: float = 0.5,
              posterior: dict[str, float] | None = None,
              depths: dict[str, float] | None = None) -> SemanticProposal:
    return SemanticProposal(branch=branch, insertion_depth=insertion_depth, landmarks=(),
                            description="", confidence=confidence, frame=0, latency_ms=1.0,
                            backend="test", branch_posterior=posterior,
                            branch_insertion_depth=depths)


def _on(b: PlaceBelief, tree: CenterlineTree, name: str) -> np.ndarray:
    return np.flatnonzero(b.branch_index == tree.index(name))


def _uniform(b: PlaceBelief) -> None:
    b.probability = np.full(b.size, 1.0 / b.size)


def _one_hot(b: PlaceBelief, index: int) -> None:
    p = np.zeros(b.size)
    p[index] = 1.0
    b.probability = p


def test_places_every_spacing_along_every_branch(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    assert b.size == 21 + 14 + 14
    np.testing.assert_allclose(b.arclength[_on(b, small_tree, "Trachea")],
                               np.arange(0.0, 41.0, 2.0))
    np.testing.assert_allclose(b.arclength[_on(b, small_tree, "RMB")], np.arange(14) * 25 / 13)
    np.testing.assert_allclose(b.positions[_on(b, small_tree, "RMB")[-1]], RMB_END, atol=1e-9)
    np.testing.assert_allclose(b.positions[_on(b, small_tree, "Trachea")[0]], TRACHEA_TOP,
                               atol=1e-9)


def test_reset_spreads_uniformly_over_the_root_branch(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    b.probability = np.full(b.size, 1.0 / b.size)  # anything else
    b.reset()
    trachea = _on(b, small_tree, "Trachea")
    np.testing.assert_allclose(b.probability[trachea], 1.0 / 21)
    assert b.probability.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(b.branch_probabilities(), [1.0, 0.0, 0.0])
    assert b.branch() == "Trachea"


def test_reset_at_a_depth_concentrates_near_it(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    b.reset("RMB", insertion_depth=0.4)  # 10 mm along the 25 mm bronchus
    rmb = _on(b, small_tree, "RMB")
    np.testing.assert_allclose(b.branch_probabilities(), [0.0, 1.0, 0.0], atol=1e-12)
    # the place nearest 10 mm: 5 · 25/13 = 9.615 mm
    assert b.arclength[int(np.argmax(b.probability))] == pytest.approx(5 * 25 / 13)
    # the mean arclength is that of a Gaussian (sigma 6 mm) at 10 mm truncated to [0, 25]
    expected = truncnorm.mean((0 - 10) / 6, (25 - 10) / 6, loc=10, scale=6)
    mean = float(b.probability[rmb] @ b.arclength[rmb])
    assert mean == pytest.approx(expected, abs=0.3)


def test_predict_moves_mass_only_a_bounded_distance_apart_from_the_floor(
        small_tree: CenterlineTree) -> None:
    s = BeliefSettings()
    b = PlaceBelief(small_tree, s)
    _one_hot(b, _on(b, small_tree, "RMB")[-1])  # RMB's far end, (15, 0, -20)
    b.predict(1)
    reach = 4 * s.motion_mm + s.spacing  # 12 mm: the kernel's support
    far = np.linalg.norm(b.positions - RMB_END, axis=1) > reach
    floor = s.relocalize / b.size
    # beyond the reach only the uniform floor: (1 - f) · 0 + f / P
    np.testing.assert_allclose(b.probability[far], floor, rtol=1e-9)
    lmb_end = _on(b, small_tree, "LMB")[-1]
    assert b.probability[lmb_end] == pytest.approx(floor, rel=1e-9)
    # the mass stayed near where it was
    assert b.mass_near(RMB_END, reach) == pytest.approx(1.0 - floor * far.sum(), rel=1e-9)


def test_predict_moves_along_the_tree_not_across_to_a_sibling(
        small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree, BeliefSettings(relocalize=0.0))
    rmb, lmb = _on(b, small_tree, "RMB"), _on(b, small_tree, "LMB")
    # RMB's second place is 2.3 mm from LMB's second place, but they are siblings:
    # mass goes to the trachea (the parent) and along RMB, never to LMB directly
    assert np.linalg.norm(b.positions[rmb[1]] - b.positions[lmb[1]]) < 2.5
    _one_hot(b, rmb[1])
    b.predict(1)
    branch_mass = b.branch_probabilities()
    assert branch_mass[small_tree.index("LMB")] == 0.0
    assert branch_mass[small_tree.index("Trachea")] > 0.0
    # from RMB's far end two frames (2 x 12 mm) do not even reach the carina (25 mm)
    _one_hot(b, rmb[-1])
    b.predict(2)
    np.testing.assert_array_equal(b.branch_probabilities(), [0.0, 1.0, 0.0])


def test_many_predicts_spread_the_belief(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    _one_hot(b, _on(b, small_tree, "RMB")[-1])
    b.predict(300)
    assert b.probability.max() < 0.1
    assert np.all(b.branch_probabilities() > 0.15)
    assert b.probability.sum() == pytest.approx(1.0)


def test_a_proposal_with_a_posterior_moves_mass_to_its_branch_and_depth(
        small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    _uniform(b)
    changed = b.observe_proposal(_proposal(
        "RMB", 0.9, insertion_depth=0.6,
        posterior={"RMB": 0.9, "LMB": 0.05, "Trachea": 0.05}, depths={"RMB": 0.6}))
    assert changed
    mass = b.branch_probabilities()
    assert mass[small_tree.index("RMB")] > 0.7
    assert b.branch() == "RMB"
    # 0.6 · 25 = 15 mm: the nearest place is 8 · 25/13 = 15.38 mm
    best = int(np.argmax(b.probability))
    assert b.branch_index[best] == small_tree.index("RMB")
    assert b.arclength[best] == pytest.approx(8 * 25 / 13)
    # the other branches got the same branch likelihood: equal mass per place
    lmb, trachea = _on(b, small_tree, "LMB"), _on(b, small_tree, "Trachea")
    np.testing.assert_allclose(b.probability[lmb], b.probability[trachea[0]], rtol=1e-9)


def test_a_proposal_depth_sharpens_along_the_branch(small_tree: CenterlineTree) -> None:
    near_top, far = PlaceBelief(small_tree), PlaceBelief(small_tree)
    for b, p in ((near_top, 0.1), (far, 0.9)):
        _uniform(b)
        b.observe_proposal(_proposal("LMB", 0.9, insertion_depth=p,
                                     posterior={"LMB": 0.9, "RMB": 0.1}))
    lmb = _on(near_top, small_tree, "LMB")
    assert near_top.arclength[lmb][np.argmax(near_top.probability[lmb])] < 5.0
    assert far.arclength[lmb][np.argmax(far.probability[lmb])] > 20.0


def test_an_answer_without_posterior_uses_its_confidence(small_tree: CenterlineTree) -> None:
    sure, unsure = PlaceBelief(small_tree), PlaceBelief(small_tree)
    for b, c in ((sure, 0.9), (unsure, 0.6)):
        _uniform(b)
        assert b.observe_proposal(_proposal("RMB", c, insertion_depth=0.5))
    rmb = small_tree.index("RMB")
    assert sure.branch_probabilities()[rmb] > unsure.branch_probabilities()[rmb]
    assert sure.branch() == unsure.branch() == "RMB"
    # the rest of the confidence is spread evenly over the other two branches: from a
    # uniform belief, LMB (14 places) and the trachea (21 places) keep a 14 : 21 ratio
    mass = sure.branch_probabilities()
    assert mass[small_tree.index("LMB")] / mass[small_tree.index("Trachea")] == \
        pytest.approx(14 / 21, rel=1e-9)


def test_a_rejected_proposal_or_an_unknown_branch_changes_nothing(
        small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    b.reset("RMB", 0.5)
    before = b.probability.copy()
    rejected = SemanticProposal.rejection("no airway visible", frame=3, latency_ms=1.0,
                                          backend="test")
    assert b.proposal_likelihood(rejected) is None
    assert not b.observe_proposal(rejected)
    np.testing.assert_array_equal(b.probability, before)
    unknown = _proposal("RB10", 0.99, posterior={"RB10": 1.0})
    assert not b.observe_proposal(unknown)
    np.testing.assert_array_equal(b.probability, before)


def test_equal_costs_are_no_evidence(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    lik = b.cost_likelihood(np.stack([RMB_END, LMB_END, TRACHEA_TOP]), np.full(3, 0.7))
    np.testing.assert_array_equal(lik, np.ones(b.size))
    b.reset("RMB", 0.5)
    before = b.probability.copy()
    b.observe_costs(np.stack([RMB_END, LMB_END]), np.array([0.3, 0.3]))
    np.testing.assert_allclose(b.probability, before, rtol=1e-12)
    # no costed pose near any place: neutral too
    far_away = np.array([[100.0, 100.0, 100.0]])
    np.testing.assert_array_equal(b.cost_likelihood(far_away, np.array([0.1])), np.ones(b.size))


def test_a_much_cheaper_pose_concentrates_the_places_near_it(
        small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)  # cost_radius 3 mm, temperature 0.1
    lik = b.cost_likelihood(np.stack([RMB_END, TRACHEA_TOP]), np.array([0.0, 1.0]))
    rmb, trachea = _on(b, small_tree, "RMB"), _on(b, small_tree, "Trachea")
    # within 3 mm of RMB's end: its last two places (0 and 1.92 mm): exp(0) = 1
    np.testing.assert_allclose(lik[rmb[-2:]], 1.0)
    # within 3 mm of the trachea's top: the places at 0 and 2 mm: exp(-1 / 0.1)
    np.testing.assert_allclose(lik[trachea[:2]], np.exp(-10.0), rtol=1e-9)
    # every other place: the median of the four covered ones, (1 + e^-10) / 2
    others = np.setdiff1d(np.arange(b.size), np.concatenate([rmb[-2:], trachea[:2]]))
    np.testing.assert_allclose(lik[others], (1.0 + np.exp(-10.0)) / 2, rtol=1e-9)
    # as evidence on a uniform belief: RMB's end doubles against the uncovered places
    _uniform(b)
    b.observe_costs(np.stack([RMB_END, TRACHEA_TOP]), np.array([0.0, 1.0]))
    assert b.probability[rmb[-1]] / b.probability[others[0]] == \
        pytest.approx(2.0 / (1.0 + np.exp(-10.0)), rel=1e-9)


def test_the_lowest_cost_near_a_place_counts(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    # two poses near RMB's end (costs 0.5 and 0.2), one at the trachea's top (0.2)
    pts = np.stack([RMB_END, RMB_END + [0.0, 0.5, 0.0], TRACHEA_TOP])
    lik = b.cost_likelihood(pts, np.array([0.5, 0.2, 0.2]))
    rmb_end = _on(b, small_tree, "RMB")[-1]
    assert lik[rmb_end] == pytest.approx(1.0)


def test_modes_are_separated_and_best_first(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    d_r = np.linalg.norm(b.positions - RMB_END, axis=1)
    d_l = np.linalg.norm(b.positions - LMB_END, axis=1)
    p = np.exp(-0.5 * (d_r / 4.0) ** 2) + 0.6 * np.exp(-0.5 * (d_l / 4.0) ** 2) + 1e-6
    b.probability = p / p.sum()
    two = b.modes(2, separation_mm=10.0)
    rmb_end, lmb_end = _on(b, small_tree, "RMB")[-1], _on(b, small_tree, "LMB")[-1]
    assert two == [rmb_end, lmb_end]  # the next-best places neighbour the first: skipped
    many = b.modes(6, separation_mm=8.0)
    assert len(many) == 6 and many[0] == rmb_end
    for i, a in enumerate(many):
        for c in many[i + 1:]:
            assert np.linalg.norm(b.positions[a] - b.positions[c]) >= 8.0
    probs = b.probability[many]
    assert np.all(np.diff(probs) <= 0.0)
    # more than fit: as many as there are
    assert len(b.modes(1000, separation_mm=30.0)) < 10


def test_place_log_prior_is_highest_at_the_mode(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    b.reset("RMB", 0.4)
    mode = int(np.argmax(b.probability))
    log_p = b.place_log_prior(b.positions)
    assert np.linalg.norm(b.positions[int(np.argmax(log_p))] - b.positions[mode]) \
        <= b.settings.spacing
    at = b.place_log_prior(np.stack([b.positions[mode], LMB_END, TRACHEA_TOP]))
    assert at[0] > at[1] and at[0] > at[2]
    assert np.all(np.isfinite(at))


def test_mass_near_sums_to_one_with_a_huge_radius(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    b.reset("LMB", 0.8)
    b.predict(3)
    assert b.mass_near(np.zeros(3), 1e6) == pytest.approx(1.0)
    assert b.mass_near(np.array([500.0, 0.0, 0.0]), 1.0) == 0.0
    assert b.branch_probabilities().sum() == pytest.approx(1.0)


def test_concentrate_puts_the_belief_around_a_position(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)  # position_sigma 4 mm
    b.concentrate(np.array([0.0, 0.0, 20.0]))
    assert b.branch() == "Trachea"
    # a line of places 2 mm apart through the point, sigma 4 mm: the seven within
    # 6 mm hold 4.63 of the 5.01 total weight (0.92)
    assert b.mass_near(np.array([0.0, 0.0, 20.0]), 6.0) > 0.85


def test_the_evidence_is_about_places_full_at_the_matched_depth(
        small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    _uniform(b)
    # the backend is split evenly between the bronchi, both matched half-way down
    # (it answers RMB): on each branch the place at the matched depth keeps the full
    # likelihood, places far along the branch a quarter of it (plus the floor's)
    lik = b.proposal_likelihood(_proposal("RMB", 0.5, insertion_depth=0.5,
                                          posterior={"RMB": 0.5, "LMB": 0.5},
                                          depths={"RMB": 0.5, "LMB": 0.5}))
    assert lik is not None
    for name in ("RMB", "LMB"):
        on = np.flatnonzero(b.branch_index == small_tree.index(name))
        mid = on[np.argmin(np.abs(b.depth[on] - 0.5))]
        end = on[np.argmin(np.abs(b.depth[on] - 1.0))]
        assert lik[mid] == pytest.approx(1.0, abs=0.02)
        ds = (b.arclength[end] - 0.5 * small_tree[name].length) / b.settings.depth_sigma_mm
        expected = (0.25 + np.exp(-0.5 * ds ** 2)) / 1.25
        assert lik[end] / lik[mid] == pytest.approx(expected, abs=0.03)
        assert lik[end] < 0.5 * lik[mid]
    # without a depth for a branch (only the answer's), its places are not reshaped
    lik2 = b.proposal_likelihood(_proposal("RMB", 0.5, insertion_depth=0.5,
                                           posterior={"RMB": 0.5, "LMB": 0.5}, depths={}))
    assert lik2 is not None
    on = np.flatnonzero(b.branch_index == small_tree.index("LMB"))
    assert np.ptp(lik2[on]) == pytest.approx(0.0, abs=1e-12)


def _mean_arclength(b: PlaceBelief, tree: CenterlineTree, name: str) -> float:
    on = _on(b, tree, name)
    return float((b.probability[on] * b.arclength[on]).sum() / b.probability[on].sum())


def test_a_measured_advance_moves_the_belief_by_it(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree, BeliefSettings(relocalize=0.0))
    trachea = _on(b, small_tree, "Trachea")
    _one_hot(b, trachea[5])  # 10 mm down the trachea
    for _ in range(4):
        b.predict_advance(3.0, 1.0)
    # 4 x 3 mm distal: 22 mm, still in the trachea (40 mm), spread about 2 mm
    assert _mean_arclength(b, small_tree, "Trachea") == pytest.approx(22.0, abs=0.3)
    assert b.mass_near(b.positions[trachea[11]], 4.0) > 0.9
    for _ in range(4):
        b.predict_advance(-3.0, 1.0)
    assert _mean_arclength(b, small_tree, "Trachea") == pytest.approx(10.0, abs=0.3)


def test_an_advance_past_the_carina_goes_into_both_children(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree, BeliefSettings(relocalize=0.0))
    _one_hot(b, _on(b, small_tree, "Trachea")[-2])  # 2 mm above the carina
    b.predict_advance(10.0, 1.0)
    mass = b.branch_probabilities()
    # 8 mm into each main bronchus, alike (the motion does not say which)
    assert mass[small_tree.index("Trachea")] < 0.01
    assert mass[small_tree.index("RMB")] == pytest.approx(mass[small_tree.index("LMB")], rel=1e-6)
    assert _mean_arclength(b, small_tree, "RMB") == pytest.approx(8.0, abs=0.5)
    # and back out: a withdrawal from RMB returns to the trachea, not into LMB
    _one_hot(b, _on(b, small_tree, "RMB")[2])  # 3.8 mm into RMB
    b.predict_advance(-6.0, 0.5)
    assert b.branch_probabilities()[small_tree.index("LMB")] == 0.0
    assert _mean_arclength(b, small_tree, "Trachea") == pytest.approx(40.0 - 2.2, abs=0.6)


def test_the_radius_holding_a_mass_is_hand_worked(small_tree: CenterlineTree) -> None:
    b = PlaceBelief(small_tree)
    trachea = _on(b, small_tree, "Trachea")
    p = np.zeros(b.size)
    p[trachea[[5, 6, 9]]] = [0.5, 0.3, 0.2]  # 10, 12 and 18 mm down the trachea
    b.probability = p
    at = b.positions[trachea[5]]
    assert b.radius_holding(at, 0.5) == 1.0  # the place itself: half a spacing
    assert b.radius_holding(at, 0.8) == pytest.approx(2.0)
    assert b.radius_holding(at, 0.9) == pytest.approx(8.0)
    assert b.radius_holding(b.positions[trachea[9]], 0.2) == 1.0
    assert b.radius_holding(b.positions[trachea[9]], 0.5) == pytest.approx(6.0)
    assert b.radius_holding(b.positions[trachea[9]], 0.6) == pytest.approx(8.0)


def test_answer_power_tempers_an_answer_without_a_posterior_only(
        small_tree: CenterlineTree) -> None:
    from dataclasses import replace

    full = PlaceBelief(small_tree)
    tempered = PlaceBelief(small_tree, replace(full.settings, answer_power=0.25))
    answer = _proposal("RMB", 0.75)  # the openai backend's: a branch and a confidence
    a, t = full.proposal_likelihood(answer), tempered.proposal_likelihood(answer)
    assert a is not None and t is not None
    np.testing.assert_allclose(t, a ** 0.25)
    on, off = _on(full, small_tree, "RMB"), _on(full, small_tree, "LMB")
    ratio = a[on].max() / a[off].max()  # 6.6 to 1 against the other bronchus, 3 branches
    assert ratio > 5
    assert t[on].max() / t[off].max() == pytest.approx(ratio ** 0.25)
    # a backend's posterior is taken as it is
    atlas = _proposal("RMB", 0.6, posterior={"RMB": 0.6, "LMB": 0.4})
    np.testing.assert_array_equal(tempered.proposal_likelihood(atlas),
                                  full.proposal_likelihood(atlas))
