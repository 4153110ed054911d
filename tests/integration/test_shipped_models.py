"""The perception models shipped in breathvl/perception/models (``make models``): they
load with their cards and, on a generated case they were not trained on, they do what
their cards' held-out metrics say, within stated tolerances."""

from __future__ import annotations

import pytest

from breathvl.evaluation.perception import evaluate_perception
from breathvl.perception.model_card import load_card
from breathvl.perception.shipped import shipped_model, shipped_model_path
from breathvl.sim.case import CaseSettings, generate_case

pytestmark = pytest.mark.slow

# Seed 2001 is the first held-out phantom of make models (training uses 1000-1035);
# 60 frames at 5 fps, no degradations, reach the right lower and upper lobes.
CASE = CaseSettings(seed=2001, frames=60, fps=5.0, degradations="none", write_depth=True)

# Tolerances. Measured on this case with the shipped models (breathvl perception eval):
# depth AbsRel 0.048, delta1 0.990 (shading 0.129, 0.847; the depth trained before on
# the renderer's look alone: 0.036, 0.990); landmarks F1@0.1 0.628, recall@1 0.514
# (lumens named at the true pose: 0.619, 0.703). The margins leave room
# for a retrained model (make models) and another machine's renderer.
MAX_ABS_REL = 0.08
MIN_DELTA1 = 0.95
MIN_ABS_REL_GAIN = 0.05      # at least this much better than shading on the same frames
MIN_LANDMARK_RECALL_1 = 0.35  # the right name somewhere in the frame
MIN_LANDMARK_F1_01 = 0.45    # the right name at the right place


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("shipped")
    generate_case(root / "seed-2001", CASE)
    return evaluate_perception([root / "seed-2001"], root / "eval")


@pytest.mark.parametrize("task", ["depth", "landmarks"])
def test_each_task_has_a_shipped_model_under_10_mb_with_a_matching_card(task: str) -> None:
    path = shipped_model(task)
    assert path == shipped_model_path(task), f"no shipped {task} model: run make models"
    assert path.stat().st_size < 10 * 1024 * 1024
    card = load_card(path, task)  # checks the sha256 of the file against the card
    assert card.metrics["held_out_cases"] and card.training["train_cases"]
    held_out = set(card.metrics["held_out_cases"])
    trained = {c["name"] for c in card.training["train_cases"]}
    assert not held_out & trained


def test_learned_depth_matches_the_ground_truth_and_beats_shading(report: dict) -> None:
    onnx, shading = report["depth"]["onnx"], report["depth"]["shading"]
    assert onnx["frames"] == shading["frames"] > 50
    assert onnx["abs_rel"] <= MAX_ABS_REL
    assert onnx["delta1"] >= MIN_DELTA1
    assert onnx["abs_rel"] <= shading["abs_rel"] - MIN_ABS_REL_GAIN


def test_learned_landmarks_find_the_labelled_branches(report: dict) -> None:
    onnx = report["landmarks"]["onnx"]
    assert onnx["recall_1"] >= MIN_LANDMARK_RECALL_1
    assert onnx["f1_0.1"] >= MIN_LANDMARK_F1_01
