"""ONNX models with their cards: parsing, checks, preprocessing and output decoding.

The models are built here with onnx.helper (a handful of nodes each), so every
expected number is worked out by hand from the graph.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from breathvl.errors import BadFrame, BreathVLError
from breathvl.perception.landmarks import OnnxLandmarkDetector
from breathvl.perception.model_card import InvalidModel, load_card, parse_card
from breathvl.perception.onnx_models import (
    OnnxDepthEstimator,
    ProviderUnavailable,
    create_session,
    preprocess,
)

OPSET = 17


def _save(tmp_path: Path, stem: str, model: onnx.ModelProto, card: dict[str, Any]) -> Path:
    path = tmp_path / f"{stem}.onnx"
    onnx.save(model, str(path))
    card = copy.deepcopy(card)
    card.setdefault("sha256", hashlib.sha256(path.read_bytes()).hexdigest())
    path.with_suffix(".json").write_text(json.dumps(card))
    return path


def _model(nodes: list, inp: Any, out: Any, inits: list | None = None) -> onnx.ModelProto:
    graph = helper.make_graph(nodes, "tiny", [inp], [out], initializer=inits or [])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m


def _channel_slice_model(w: int, h: int, c0: int, c1: int, layout: str = "NCHW",
                         out_name: str = "out") -> onnx.ModelProto:
    """Output = input channels [c0, c1) as (1, c1 - c0, h, w) (NHWC input transposed)."""
    shape = [1, 3, h, w] if layout == "NCHW" else [1, h, w, 3]
    inp = helper.make_tensor_value_info("image", TensorProto.FLOAT, shape)
    out = helper.make_tensor_value_info(out_name, TensorProto.FLOAT, [1, c1 - c0, h, w])
    nodes, src = [], "image"
    if layout == "NHWC":
        nodes.append(helper.make_node("Transpose", ["image"], ["nchw"], perm=[0, 3, 1, 2]))
        src = "nchw"
    inits = [numpy_helper.from_array(np.array([c0], np.int64), "starts"),
             numpy_helper.from_array(np.array([c1], np.int64), "ends"),
             numpy_helper.from_array(np.array([1], np.int64), "axes")]
    nodes.append(helper.make_node("Slice", [src, "starts", "ends", "axes"], [out_name]))
    return _model(nodes, inp, out, inits)


def _mean_model(w: int, h: int) -> onnx.ModelProto:
    """Output = mean over the 3 channels, (1, 1, h, w)."""
    inp = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w])
    out = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, h, w])
    node = helper.make_node("ReduceMean", ["image"], ["depth"], axes=[1], keepdims=1)
    return _model([node], inp, out)


def _points_model(w: int, h: int, rows: np.ndarray) -> onnx.ModelProto:
    """Output = rows (1, N, 3) + 0 * mean(input): fixed points that still read the input."""
    inp = helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, h, w])
    out = helper.make_tensor_value_info("points", TensorProto.FLOAT, [1, rows.shape[0], 3])
    inits = [numpy_helper.from_array(rows[None].astype(np.float32), "rows"),
             numpy_helper.from_array(np.zeros((1, 1, 1), np.float32), "zero")]
    nodes = [helper.make_node("ReduceMean", ["image"], ["m"], axes=[1, 2, 3], keepdims=0),
             helper.make_node("Mul", ["m", "zero"], ["z"]),
             helper.make_node("Add", ["rows", "z"], ["points"])]
    return _model(nodes, inp, out, inits)


def depth_card(w: int, h: int, kind: str = "inverse_depth", **inp: Any) -> dict[str, Any]:
    return {"format_version": 1, "task": "depth", "name": "tiny-depth", "version": "0.1",
            "input": {"width": w, "height": h, **inp}, "output": {"kind": kind},
            "training": {"data": "none"}, "metrics": {}}


def lmk_card(w: int, h: int, names: list[str], fmt: str, **out: Any) -> dict[str, Any]:
    return {"format_version": 1, "task": "landmarks", "name": "tiny-lmk", "version": "0.1",
            "input": {"width": w, "height": h},
            "output": {"format": fmt, "names": names, **out}}


def const_frame(w: int, h: int, rgb: tuple[int, int, int]) -> np.ndarray:
    return np.full((h, w, 3), rgb, dtype=np.uint8)


# -- cards -------------------------------------------------------------------------------


def test_card_fields_are_parsed_with_defaults() -> None:
    card = parse_card({**depth_card(8, 6), "sha256": "ab" * 32})
    assert card.task == "depth" and card.output.kind == "inverse_depth"
    assert card.input.layout == "NCHW" and card.input.color == "RGB"
    assert card.input.scale == pytest.approx(1 / 255) and card.input.std == (1.0, 1.0, 1.0)


@pytest.mark.parametrize(("patch", "field"), [
    ({"input": {"width": 8, "height": 6, "layout": "NCWH"}}, "input.layout"),
    ({"input": {"width": 0, "height": 6}}, "input.width"),
    ({"input": {"width": 8, "height": 6, "std": [1, 0, 1]}}, "input.std"),
    ({"input": {"width": 8, "height": 6, "mean": [0, 0]}}, "input.mean"),
    ({"output": {}}, "output.kind"),
    ({"output": {"kind": "depth", "scale": 2}}, "output.scale"),
    ({"sha256": "not-hex"}, "sha256"),
    ({"version": None}, "version"),
])
def test_invalid_card_field_is_named_with_the_file(tmp_path: Path, patch: dict[str, Any],
                                                   field: str) -> None:
    card = {**depth_card(8, 6), **patch}
    path = _save(tmp_path, "m", _mean_model(8, 6), card)
    with pytest.raises(InvalidModel) as err:
        load_card(path)
    assert field in str(err.value) and str(path.with_suffix(".json")) in str(err.value)


def test_landmark_card_rejects_repeated_names_and_unknown_task() -> None:
    with pytest.raises(InvalidModel, match="output.names.*RB1"):
        parse_card({**lmk_card(8, 6, ["RB1", "RB1"], "points"), "sha256": "0" * 64})
    with pytest.raises(InvalidModel, match="task"):
        parse_card({**depth_card(8, 6), "task": "segmentation", "sha256": "0" * 64})
    with pytest.raises(InvalidModel, match="format_version 2"):
        parse_card({**depth_card(8, 6), "format_version": 2, "sha256": "0" * 64})


def test_missing_card_missing_model_and_bad_json(tmp_path: Path) -> None:
    with pytest.raises(InvalidModel, match="does not exist"):
        OnnxDepthEstimator(tmp_path / "absent.onnx")
    path = tmp_path / "m.onnx"
    onnx.save(_mean_model(8, 6), str(path))
    with pytest.raises(InvalidModel, match=r"no model card: expected .*m\.json"):
        OnnxDepthEstimator(path)
    path.with_suffix(".json").write_text("{not json")
    with pytest.raises(InvalidModel, match="not readable JSON"):
        OnnxDepthEstimator(path)


def test_sha256_mismatch_names_both_digests(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _mean_model(8, 6), {**depth_card(8, 6), "sha256": "0" * 64})
    actual = hashlib.sha256(path.read_bytes()).hexdigest()
    with pytest.raises(InvalidModel) as err:
        OnnxDepthEstimator(path)
    assert actual in str(err.value) and "0" * 64 in str(err.value)


def test_card_of_another_task_is_refused(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _mean_model(8, 6), depth_card(8, 6))
    with pytest.raises(InvalidModel, match="declares task 'depth', expected 'landmarks'"):
        OnnxLandmarkDetector(path)


# -- model vs card -----------------------------------------------------------------------


def test_input_size_other_than_the_card_is_refused(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _mean_model(8, 6), depth_card(6, 8))
    with pytest.raises(InvalidModel, match=r"input tensor has shape \[1, 3, 6, 8\].*\[1, 3, 8, 6\]"):
        OnnxDepthEstimator(path)


def test_layout_other_than_the_model_is_refused(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _mean_model(8, 6), depth_card(8, 6, layout="NHWC"))
    with pytest.raises(InvalidModel, match="input tensor"):
        OnnxDepthEstimator(path)


def test_named_tensors_must_exist(tmp_path: Path) -> None:
    card = depth_card(8, 6)
    card["input"]["name"] = "pixels"
    path = _save(tmp_path, "m", _mean_model(8, 6), card)
    with pytest.raises(InvalidModel, match="no input tensor 'pixels'.*'image'"):
        OnnxDepthEstimator(path)
    card = depth_card(8, 6)
    card["output"]["name"] = "disparity"
    path = _save(tmp_path, "m2", _mean_model(8, 6), card)
    with pytest.raises(InvalidModel, match="no output tensor 'disparity'.*'depth'"):
        OnnxDepthEstimator(path)


def test_landmark_count_other_than_the_output_is_refused(tmp_path: Path) -> None:
    rows = np.zeros((2, 3))
    path = _save(tmp_path, "m", _points_model(8, 6, rows),
                 lmk_card(8, 6, ["RB1", "RB2", "RB3"], "points"))
    with pytest.raises(InvalidModel, match=r"output tensor has shape \[1, 2, 3\].*\[1, 3, 3\]"):
        OnnxLandmarkDetector(path)


# -- providers ---------------------------------------------------------------------------


def test_unavailable_provider_is_an_error_listing_the_available_ones(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _mean_model(8, 6), depth_card(8, 6))
    with pytest.raises(ProviderUnavailable) as err:
        OnnxDepthEstimator(path, providers=["NoSuchExecutionProvider"])
    msg = str(err.value)
    assert "NoSuchExecutionProvider" in msg and "CPUExecutionProvider" in msg
    assert isinstance(err.value, BreathVLError)
    with pytest.raises(ProviderUnavailable):
        create_session(path, providers=[])


def test_session_uses_exactly_the_requested_providers(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _mean_model(8, 6), depth_card(8, 6))
    session = create_session(path, intra_op_threads=1)
    assert session.get_providers() == ["CPUExecutionProvider"]


# -- preprocessing and depth -------------------------------------------------------------


def test_preprocess_nchw_nhwc_rgb_bgr_scale_mean_std() -> None:
    frame = const_frame(4, 2, (51, 102, 153))
    spec = parse_card({**depth_card(4, 2, mean=[0.1, 0.2, 0.3], std=[0.5, 0.5, 2.0]),
                       "sha256": "0" * 64}).input
    x = preprocess(frame, spec)
    assert x.shape == (1, 3, 2, 4) and x.dtype == np.float32
    assert x[0, :, 0, 0] == pytest.approx([(0.2 - 0.1) / 0.5, (0.4 - 0.2) / 0.5,
                                           (0.6 - 0.3) / 2.0])
    bgr = preprocess(frame, spec.model_copy(update={"color": "BGR", "layout": "NHWC"}))
    assert bgr.shape == (1, 2, 4, 3)
    assert bgr[0, 1, 3] == pytest.approx([(0.6 - 0.1) / 0.5, (0.4 - 0.2) / 0.5,
                                          (0.2 - 0.3) / 2.0])


@pytest.mark.parametrize(("kind", "expected"), [("inverse_depth", 2.5), ("depth", 0.4)])
def test_depth_and_inverse_depth(tmp_path: Path, kind: str, expected: float) -> None:
    # channel mean of (51, 102, 153) / 255 = (0.2 + 0.4 + 0.6) / 3 = 0.4
    path = _save(tmp_path, "m", _mean_model(8, 6), depth_card(8, 6, kind=kind))
    est = OnnxDepthEstimator(path)
    assert est.name == "onnx"
    z = est.estimate(const_frame(20, 10, (51, 102, 153)))
    assert z.shape == (10, 20) and z.dtype == np.float32
    assert np.allclose(z, expected, rtol=1e-6)


def test_inverse_depth_of_zero_is_large_but_finite_and_positive(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _channel_slice_model(8, 6, 0, 1),
                 depth_card(8, 6, kind="inverse_depth"))
    frame = const_frame(8, 6, (51, 0, 0))
    frame[:3] = 0  # top half: zero inverse depth
    z = OnnxDepthEstimator(path).estimate(frame)
    assert np.all(np.isfinite(z)) and np.all(z > 0)
    assert np.allclose(z[3:], 5.0) and np.all(z[:3] > 1e5)


@pytest.mark.parametrize(("layout", "color", "channel"), [
    ("NCHW", "RGB", 0), ("NCHW", "BGR", 2), ("NHWC", "RGB", 0), ("NHWC", "BGR", 2)])
def test_depth_reads_the_right_channel_in_every_layout(tmp_path: Path, layout: str,
                                                       color: str, channel: int) -> None:
    # model: output = its input channel 0 (frame red for RGB, blue for BGR), as depth
    w, h = 5, 3
    path = _save(tmp_path, "m", _channel_slice_model(w, h, 0, 1, layout=layout),
                 depth_card(w, h, kind="depth", layout=layout, color=color, scale=1.0))
    rng = np.random.default_rng(0)
    frame = rng.integers(1, 255, size=(h, w, 3), dtype=np.uint8)
    z = OnnxDepthEstimator(path).estimate(frame)
    assert np.array_equal(z, frame[..., channel].astype(np.float32))


def test_depth_output_is_resized_bilinearly_to_the_frame(tmp_path: Path) -> None:
    # frame 8x4 -> input 4x2 by area averaging of 2x2 blocks; output back to 8x4
    path = _save(tmp_path, "m", _channel_slice_model(4, 2, 0, 1),
                 depth_card(4, 2, kind="depth", scale=1.0))
    frame = np.zeros((4, 8, 3), np.uint8)
    frame[:, :4, 0] = 10
    frame[:, 4:, 0] = 30
    z = OnnxDepthEstimator(path).estimate(frame)
    # model map columns 10 10 30 30; bilinear upsampling by 2 (half-pixel centres)
    assert z[0].tolist() == pytest.approx([10, 10, 10, 15, 25, 30, 30, 30])
    assert np.allclose(z, z[0])


def test_bad_frame_is_refused(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _mean_model(8, 6), depth_card(8, 6))
    with pytest.raises(BadFrame):
        OnnxDepthEstimator(path).estimate(np.zeros((6, 8, 3), np.float32))  # type: ignore[arg-type]


# -- landmarks ---------------------------------------------------------------------------


def test_points_logit_visibility_and_mapping_to_a_non_square_frame(tmp_path: Path) -> None:
    rows = np.array([[0.0, 0.25, 0.5], [2.0, 1.0, 0.0]])
    path = _save(tmp_path, "m", _points_model(8, 6, rows),
                 lmk_card(8, 6, ["RB1", "LB6"], "points", visibility="logit"))
    det = OnnxLandmarkDetector(path)
    assert det.name == "onnx" and det.names == ["RB1", "LB6"]
    a, b = det.detect(const_frame(160, 120, (90, 60, 50)))
    assert (a.name, a.x, a.y, a.source) == ("RB1", 40.0, 60.0, "model")
    assert a.visibility == pytest.approx(0.5)
    assert (b.name, b.x, b.y) == ("LB6", 160.0, 0.0)
    assert b.visibility == pytest.approx(1 / (1 + math.exp(-2.0)))


def test_points_probability_visibility_is_clipped(tmp_path: Path) -> None:
    rows = np.array([[1.5, 0.5, 0.5], [-0.2, 0.5, 0.5]])
    path = _save(tmp_path, "m", _points_model(8, 6, rows),
                 lmk_card(8, 6, ["RB1", "RB2"], "points", visibility="probability"))
    a, b = OnnxLandmarkDetector(path).detect(const_frame(16, 12, (0, 0, 0)))
    assert (a.visibility, b.visibility) == (1.0, 0.0)
    assert (a.x, a.y) == (8.0, 6.0)


def _bright_block_frame() -> np.ndarray:
    """160 x 120 frame, model input 40 x 30 (x4): red 255 on model pixel (i=10, j=25),
    red 51 (0.2) on its right neighbour (i=10, j=26); green 255 on (i=3, j=2)."""
    frame = np.zeros((120, 160, 3), np.uint8)
    frame[40:44, 100:104, 0] = 255
    frame[40:44, 104:108, 0] = 51
    frame[12:16, 8:12, 1] = 255
    return frame


def test_heatmap_soft_argmax_maps_back_to_frame_pixels(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _channel_slice_model(40, 30, 0, 2),
                 lmk_card(40, 30, ["RB1", "RB2"], "heatmaps", visibility="probability"))
    a, b = OnnxLandmarkDetector(path).detect(_bright_block_frame())
    # RB1: weights 1.0 at x = 25.5 and 0.2 at x = 26.5 (map px), y = 10.5 -> x4 to frame
    assert a.name == "RB1" and a.visibility == pytest.approx(1.0)
    assert a.x == pytest.approx(4 * (25.5 * 1.0 + 26.5 * 0.2) / 1.2)
    assert a.y == pytest.approx(4 * 10.5)
    assert (b.name, b.x, b.y) == ("RB2", pytest.approx(4 * 2.5), pytest.approx(4 * 3.5))


def test_heatmap_argmax_with_parabola_refinement(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _channel_slice_model(40, 30, 0, 1),
                 lmk_card(40, 30, ["RB1"], "heatmaps", position="argmax"))
    (a,) = OnnxLandmarkDetector(path).detect(_bright_block_frame())
    # samples 0, 1, 0.2 around the peak: offset = 0.5 (0 - 0.2) / (0 - 2 + 0.2) = 1/18
    assert a.x == pytest.approx(4 * (25.5 + 1 / 18))
    assert a.y == pytest.approx(4 * 10.5)


def test_heatmap_soft_argmax_window_ignores_far_mass(tmp_path: Path) -> None:
    path = _save(tmp_path, "m", _channel_slice_model(40, 30, 0, 1),
                 lmk_card(40, 30, ["RB1"], "heatmaps", window=1))
    frame = _bright_block_frame()
    frame[100:104, 20:24, 0] = 200  # a second, weaker blob far away
    (a,) = OnnxLandmarkDetector(path).detect(frame)
    assert a.x == pytest.approx(4 * (25.5 * 1.0 + 26.5 * 0.2) / 1.2)
    assert a.y == pytest.approx(4 * 10.5)


def test_float16_model_input(tmp_path: Path) -> None:
    inp = helper.make_tensor_value_info("image", TensorProto.FLOAT16, [1, 3, 6, 8])
    out = helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, 6, 8])
    nodes = [helper.make_node("Cast", ["image"], ["f"], to=TensorProto.FLOAT),
             helper.make_node("ReduceMean", ["f"], ["depth"], axes=[1], keepdims=1)]
    path = _save(tmp_path, "m", _model(nodes, inp, out), depth_card(8, 6, kind="depth"))
    z = OnnxDepthEstimator(path).estimate(const_frame(8, 6, (51, 102, 153)))
    assert np.allclose(z, 0.4, atol=1e-3)
