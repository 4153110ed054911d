"""``breathvl perception eval`` on a generated phantom case (seed 11, 45 frames with
depth.npz, generated once for the module, ~15 s).

45 frames rather than fewer: the scope reaches the carina only at frame 40, so
shorter cases have no ground-truth landmark and the lumens' score would be the empty
1.0. The ONNX models are built here with onnx.helper (a constant depth, fixed
points), so their expected scores are computed from the case's own files with plain
numpy, independently of the module under test.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from breathvl.airway.io import load_case_map
from breathvl.cli import main
from breathvl.io.case import read_case

pytestmark = pytest.mark.slow

FRAMES = 45
TOP_KEYS = {"depth", "landmarks", "latency_ms"}


@pytest.fixture(scope="module")
def depth_case(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from breathvl.sim.case import CaseSettings, generate_case

    out = tmp_path_factory.mktemp("perception") / "case11"
    generate_case(out, CaseSettings(seed=11, frames=FRAMES, write_depth=True))
    return out


def _linked_copy(case: Path, dest: Path, skip: tuple[str, ...] = ()) -> Path:
    """A case folder whose files are symlinks to ``case``'s, without ``skip``."""
    dest.mkdir(parents=True)
    for f in case.iterdir():
        if f.name not in skip:
            (dest / f.name).symlink_to(f)
    return dest


def _run(capsys: pytest.CaptureFixture[str], *args: str | Path) -> tuple[int, str, str]:
    rc = main(["perception", "eval", *map(str, args)])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _eval(capsys: pytest.CaptureFixture[str], out: Path, *args: str | Path) -> dict[str, Any]:
    rc, stdout, err = _run(capsys, "--out", out, *args)
    assert rc == 0, err
    assert "| shading |" in stdout  # the table is printed
    report: dict[str, Any] = json.loads((out / "perception.json").read_text())
    assert (out / "perception.md").read_text() in stdout
    return report


# -- tiny ONNX models ---------------------------------------------------------------------
def _save_model(path: Path, model: onnx.ModelProto, card: dict[str, Any]) -> Path:
    onnx.save(model, str(path))
    card["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    path.with_suffix(".json").write_text(json.dumps(card))
    return path


def _graph_model(nodes: list[Any], inp: Any, out: Any, inits: list[Any]) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "tiny", [inp], [out], initializer=inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


def constant_depth_model(path: Path, value: float = 2.0, side: int = 16) -> Path:
    """Depth = ``value`` everywhere (0 · mean(input) + value, so it reads its input)."""
    inp = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, side, side])
    out = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, side, side])
    inits = [numpy_helper.from_array(np.zeros((1,), np.float32), "zero"),
             numpy_helper.from_array(np.full((1,), value, np.float32), "value")]
    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], axes=[1], keepdims=1),
             helper.make_node("Mul", ["m", "zero"], ["z"]),
             helper.make_node("Add", ["z", "value"], ["depth"])]
    card = {"format_version": 1, "task": "depth", "name": "constant", "version": "0",
            "input": {"width": side, "height": side}, "output": {"kind": "depth"}}
    return _save_model(path, _graph_model(nodes, inp, out, inits), card)


def fixed_points_model(path: Path, names: list[str], rows: np.ndarray, side: int = 16) -> Path:
    """Landmarks at fixed (visibility, u, v) rows whatever the frame."""
    inp = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, side, side])
    out = helper.make_tensor_value_info("points", TensorProto.FLOAT, [1, len(names), 3])
    inits = [numpy_helper.from_array(rows[None].astype(np.float32), "rows"),
             numpy_helper.from_array(np.zeros((1, 1, 1), np.float32), "zero")]
    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], axes=[1, 2, 3], keepdims=0),
             helper.make_node("Mul", ["m", "zero"], ["z"]),
             helper.make_node("Add", ["rows", "z"], ["points"])]
    card = {"format_version": 1, "task": "landmarks", "name": "fixed", "version": "0",
            "input": {"width": side, "height": side},
            "output": {"format": "points", "names": names, "visibility": "probability"}}
    return _save_model(path, _graph_model(nodes, inp, out, inits), card)


# -- the default run ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def default_report(depth_case: Path, tmp_path_factory: pytest.TempPathFactory
                   ) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("perception_out")
    assert main(["perception", "eval", "--cases", str(depth_case), "--out", str(out),
                 "--no-shipped"]) == 0
    report: dict[str, Any] = json.loads((out / "perception.json").read_text())
    report["_md"] = (out / "perception.md").read_text()
    return report


def test_report_layout_has_the_classical_backends_only(default_report: dict[str, Any]) -> None:
    assert TOP_KEYS <= set(default_report)
    assert set(default_report["depth"]) == {"shading"}
    assert set(default_report["landmarks"]) == {"lumens"}
    assert set(default_report["latency_ms"]) == {"depth/shading", "landmarks/lumens"}
    for lat in default_report["latency_ms"].values():
        assert 0.0 < lat["p50"] <= lat["p95"] and lat["n"] == FRAMES
    assert default_report["ground_truth_depth"] == {"case11": "depth.npz"}
    md = default_report["_md"]
    assert "| shading |" in md and "| lumens |" in md


def test_shading_depth_is_in_range_and_beats_a_constant(default_report: dict[str, Any],
                                                         depth_case: Path) -> None:
    m = default_report["depth"]["shading"]
    assert m["frames"] == FRAMES and m["skipped_frames"] == 0
    assert 0.0 <= m["abs_rel"] < 1.0 and 0.0 < m["delta1"] <= 1.0
    assert m["per_case"]["case11"]["delta1"] == pytest.approx(m["delta1"])
    # Measured on this case: delta1 0.87 (0.79 to 0.91 per frame); a constant depth (no
    # information at all) gets 0.30 to 0.41 (computed below). 0.7 leaves room for codec
    # and renderer changes while failing an estimator that has lost the fall-off of
    # the scope's light (or a metric that stopped median-scaling).
    assert m["delta1"] > 0.7
    assert m["delta1"] > _constant_predictor(depth_case)[1] + 0.3


def test_lumens_named_at_the_true_pose_find_the_carina_landmarks(
        default_report: dict[str, Any], depth_case: Path) -> None:
    m = default_report["landmarks"]["lumens"]
    assert m["frames"] == FRAMES
    for key in ("f1_0.1", "f1_1", "precision_1", "recall_1"):
        assert 0.0 <= m[key] <= 1.0
    n_gt = sum(len(lb.landmarks) for lb in read_case(depth_case).labels)
    assert n_gt > 0  # RMB from frame 40 on
    c = m["counts_1"]
    assert c["tp"] + c["fn"] == n_gt  # every ground-truth landmark is a hit or a miss
    assert m["f1_1"] > 0.0


# -- ground-truth depth by ray casting ----------------------------------------------------
def test_ray_cast_ground_truth_equals_depth_npz(depth_case: Path, tmp_path: Path) -> None:
    from breathvl.evaluation.perception import GroundTruthDepth

    case = read_case(depth_case)
    stack = np.load(depth_case / "depth.npz")["depth"].astype(np.float32)
    no_npz = read_case(_linked_copy(depth_case, tmp_path / "case11", skip=("depth.npz",)))
    gt = GroundTruthDepth(no_npz, load_case_map(no_npz))
    assert gt.source == "ray cast"
    for i in (0, 20, 44):
        cast = gt(i, case.poses_gt[i])
        assert cast.shape == stack[i].shape and cast.dtype == np.float32
        np.testing.assert_array_equal(cast == 0, stack[i] == 0)
        # depth.npz is float16: within one float16 step (2**-10 relative)
        np.testing.assert_allclose(cast, stack[i], rtol=2.0 ** -10, atol=0.0)


def test_case_without_depth_npz_is_scored_on_the_ray_cast(
        depth_case: Path, tmp_path: Path, default_report: dict[str, Any],
        capsys: pytest.CaptureFixture[str]) -> None:
    no_npz = _linked_copy(depth_case, tmp_path / "case11", skip=("depth.npz",))
    report = _eval(capsys, tmp_path / "out", "--cases", no_npz, "--no-shipped")
    assert report["ground_truth_depth"] == {"case11": "ray cast"}
    ref = default_report["depth"]["shading"]
    assert report["depth"]["shading"]["abs_rel"] == pytest.approx(ref["abs_rel"], abs=1e-3)
    assert report["depth"]["shading"]["delta1"] == pytest.approx(ref["delta1"], abs=1e-3)


# -- onnx backends ------------------------------------------------------------------------
def _constant_predictor(case: Path) -> tuple[float, float]:
    """(abs_rel, delta1) of a constant depth on the case: median scaling makes it
    median(gt) everywhere; mean over frames."""
    stack = np.load(case / "depth.npz")["depth"].astype(np.float64)
    a, d = [], []
    for g in stack:
        g = g[g > 0]
        m = np.median(g)
        a.append(np.mean(np.abs(m - g) / g))
        d.append(np.mean(np.maximum(m / g, g / m) < 1.25))
    return float(np.mean(a)), float(np.mean(d))


def test_onnx_backends_appear_and_are_scored(depth_case: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    depth_model = constant_depth_model(tmp_path / "const.onnx")
    # RMB always at the centre (visibility 0.9), LMB at a corner below the threshold
    rows = np.array([[0.9, 0.5, 0.5], [0.2, 0.05, 0.05]])
    lmk_model = fixed_points_model(tmp_path / "fixed.onnx", ["RMB", "LMB"], rows)
    report = _eval(capsys, tmp_path / "out", "--cases", depth_case, "--no-shipped",
                   "--depth-model", depth_model, "--landmark-model", lmk_model,
                   "--providers", "CPUExecutionProvider")
    assert set(report["depth"]) == {"shading", "onnx"}
    assert set(report["landmarks"]) == {"lumens", "onnx"}
    assert {"depth/onnx", "landmarks/onnx"} <= set(report["latency_ms"])
    assert report["models"] == {"depth": str(depth_model), "landmarks": str(lmk_model)}

    abs_rel, delta1 = _constant_predictor(depth_case)
    assert report["depth"]["onnx"]["abs_rel"] == pytest.approx(abs_rel, rel=1e-6)
    assert report["depth"]["onnx"]["delta1"] == pytest.approx(delta1, rel=1e-6)

    # expected counts from labels.jsonl: one RMB at (100, 100) per frame (LMB dropped)
    labels = read_case(depth_case).labels
    gt_rmb = [lm for lb in labels for lm in lb.landmarks if lm.name == "RMB"]
    n_gt = sum(len(lb.landmarks) for lb in labels)
    near = sum(math.hypot(lm.x - 100.0, lm.y - 100.0) <= 20.0 for lm in gt_rmb)
    m = report["landmarks"]["onnx"]
    assert m["counts_1"] == {"tp": len(gt_rmb), "fp": FRAMES - len(gt_rmb),
                             "fn": n_gt - len(gt_rmb)}
    assert m["counts_0.1"] == {"tp": near, "fp": FRAMES - near, "fn": n_gt - near}
    assert m["f1_1"] == pytest.approx(2 * len(gt_rmb) / (2 * len(gt_rmb) + FRAMES - len(gt_rmb)
                                                         + n_gt - len(gt_rmb)))


def test_shipped_depth_model_is_used_unless_no_shipped(
        depth_case: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    import breathvl.evaluation.perception as pe

    model = constant_depth_model(tmp_path / "depth.onnx")
    monkeypatch.setattr(pe, "shipped_model", lambda task: model if task == "depth" else None)
    shipped = _eval(capsys, tmp_path / "a", "--cases", depth_case, "--frames", "3")
    assert set(shipped["depth"]) == {"shading", "onnx"}
    assert shipped["models"] == {"depth": str(model), "landmarks": None}
    off = _eval(capsys, tmp_path / "b", "--cases", depth_case, "--frames", "3", "--no-shipped")
    assert set(off["depth"]) == {"shading"}


# -- frame selection ----------------------------------------------------------------------
def test_frames_limits_each_case(depth_case: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    report = _eval(capsys, tmp_path / "out", "--cases", depth_case, "--frames", "10",
                   "--no-shipped")
    assert report["depth"]["shading"]["frames"] == 10
    assert report["landmarks"]["lumens"]["frames"] == 10
    assert report["latency_ms"]["depth/shading"]["n"] == 10
    assert report["frames_limit"] == 10


def test_frames_without_ground_truth_are_skipped(depth_case: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    case = _linked_copy(depth_case, tmp_path / "case11", skip=("labels.jsonl",))
    lines = (depth_case / "labels.jsonl").read_text().splitlines()
    edited = []
    for i, line in enumerate(lines):
        d = json.loads(line)
        if i < 5:
            d.update(has_gt=False, branch=None, insertion_depth=None, landmarks=[])
        edited.append(json.dumps(d))
    (case / "labels.jsonl").write_text("\n".join(edited) + "\n")
    report = _eval(capsys, tmp_path / "out", "--cases", case, "--frames", "12", "--no-shipped")
    assert report["depth"]["shading"]["frames"] == 7
    assert report["landmarks"]["lumens"]["frames"] == 7
    assert report["latency_ms"]["depth/shading"]["n"] == 7
    assert report["latency_ms"]["landmarks/lumens"]["n"] == 12  # the tracker sees them all


# -- bad input ----------------------------------------------------------------------------
def test_a_folder_that_is_not_a_case_is_an_error(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "empty").mkdir()
    rc, _, err = _run(capsys, "--cases", tmp_path / "empty", "--out", tmp_path / "out")
    assert rc == 2
    assert "lacks camera.json, poses_gt.tum, labels.jsonl" in err


def test_a_case_without_labels_is_an_error(depth_case: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    case = _linked_copy(depth_case, tmp_path / "case11", skip=("labels.jsonl",))
    rc, _, err = _run(capsys, "--cases", case, "--out", tmp_path / "out")
    assert rc == 2 and "lacks labels.jsonl" in err


@pytest.mark.parametrize(("cut", "message"), [
    ((slice(0, 40),), "holds 40 depth maps but the case has 45 frames"),
    ((slice(None), slice(0, 100), slice(0, 100)), "100x100 px depth maps but the video is "
                                                  "200x200 px"),
])
def test_a_depth_npz_that_does_not_match_the_video_is_an_error(
        depth_case: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        cut: tuple[slice, ...], message: str) -> None:
    case = _linked_copy(depth_case, tmp_path / "case11", skip=("depth.npz",))
    stack = np.load(depth_case / "depth.npz")["depth"]
    np.savez_compressed(case / "depth.npz", depth=stack[cut])
    rc, _, err = _run(capsys, "--cases", case, "--out", tmp_path / "out")
    assert rc == 2
    assert "depth.npz" in err and message in err


def test_an_unreadable_model_is_an_error(depth_case: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    model = constant_depth_model(tmp_path / "broken.onnx")
    card = json.loads(model.with_suffix(".json").read_text())
    model.write_bytes(b"not an onnx model")
    card["sha256"] = hashlib.sha256(model.read_bytes()).hexdigest()
    model.with_suffix(".json").write_text(json.dumps(card))
    rc, _, err = _run(capsys, "--cases", depth_case, "--out", tmp_path / "out",
                      "--depth-model", model)
    assert rc == 2 and "onnxruntime cannot load" in err and "broken.onnx" in err
    rc, _, err = _run(capsys, "--cases", depth_case, "--out", tmp_path / "out2",
                      "--landmark-model", tmp_path / "missing.onnx")
    assert rc == 2 and "missing.onnx does not exist" in err


def test_frames_must_be_positive(depth_case: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _run(capsys, "--cases", depth_case, "--out", tmp_path / "out", "--frames", "0")
    assert rc == 2 and "--frames must be at least 1" in err


def test_repeated_case_names_are_an_error(depth_case: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    other = _linked_copy(depth_case, tmp_path / "x" / "case11")
    rc, _, err = _run(capsys, "--cases", depth_case, other, "--out", tmp_path / "out")
    assert rc == 2 and "must be distinct" in err


def test_two_cases_are_averaged(depth_case: Path, tmp_path: Path,
                                capsys: pytest.CaptureFixture[str]) -> None:
    other = _linked_copy(depth_case, tmp_path / "case11b")
    report = _eval(capsys, tmp_path / "out", "--cases", depth_case, other, "--frames", "4",
                   "--no-shipped")
    m = report["depth"]["shading"]
    assert set(m["per_case"]) == {"case11", "case11b"}
    assert m["per_case"]["case11"]["abs_rel"] == pytest.approx(m["abs_rel"])
    assert m["std"]["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert m["frames"] == 8
