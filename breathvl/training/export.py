"""ONNX export of a trained network, checked against torch, with its model card.

The card (``docs/model-card.md``) is written next to the model with the same stem;
its ``sha256`` is the exported file's, so :func:`breathvl.perception.model_card.
load_card` refuses a model and card that do not belong together.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from breathvl.errors import BreathVLError
from breathvl.perception.model_card import CARD_FORMAT_VERSION, card_path, parse_card, sha256_of
from breathvl.perception.onnx_models import create_session, preprocess
from breathvl.training.dataset import INPUT_SPEC
from breathvl.training.train import to_input

OPSET = 17


class ExportMismatch(BreathVLError):
    """The exported ONNX model does not compute what the torch model computes."""


def export_onnx(net: nn.Module, path: Path, output_name: str) -> None:
    """Export ``net`` (eval mode, batch 1, INPUT_SPEC's size) to ``path``."""
    net.eval()
    dummy = torch.zeros(1, 3, INPUT_SPEC.height, INPUT_SPEC.width)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        # the TorchScript exporter needs no onnxscript; its deprecation notice is noise
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(net, (dummy,), str(path), input_names=["image"],
                          output_names=[output_name], opset_version=OPSET, dynamo=False,
                          do_constant_folding=True)


def verify_export(net: nn.Module, path: Path, images: NDArray[np.uint8],
                  rtol: float = 1e-3, atol: float = 1e-4) -> float:
    """Run the ONNX model (onnxruntime, CPU, through the card's own preprocessing) and
    the torch model on ``images`` ((N, S, S, 3) uint8); returns the largest absolute
    difference. Raises ExportMismatch beyond ``atol + rtol * |torch|``."""
    sess = create_session(path)  # CPU, as the library loads models
    name = sess.get_inputs()[0].name
    worst = 0.0
    net.eval()
    for img in images:
        with torch.no_grad():
            want = net(to_input(img[None])).numpy()
        got = sess.run(None, {name: preprocess(img, INPUT_SPEC)})[0]
        diff = np.abs(got - want)
        worst = max(worst, float(diff.max()))
        if np.any(diff > atol + rtol * np.abs(want)):
            raise ExportMismatch(f"{path}: onnxruntime and torch differ by up to "
                                 f"{float(diff.max()):.3g} (tolerance {atol} + {rtol}·|y|)")
    return worst


def write_card(model: Path, task: str, name: str, version: str, output: dict[str, Any],
               training: dict[str, Any], metrics: dict[str, Any] | None = None) -> Path:
    """Write (or rewrite) the card of ``model`` and validate it; returns its path."""
    card = {
        "format_version": CARD_FORMAT_VERSION,
        "task": task,
        "name": name,
        "version": version,
        "input": {"name": "image", "width": INPUT_SPEC.width, "height": INPUT_SPEC.height,
                  "layout": INPUT_SPEC.layout, "color": INPUT_SPEC.color,
                  "scale": INPUT_SPEC.scale, "mean": list(INPUT_SPEC.mean),
                  "std": list(INPUT_SPEC.std)},
        "output": output,
        "sha256": sha256_of(model),
        "training": training,
        "metrics": metrics,
    }
    parse_card(card, card_path(model))  # the card this writes must be one the library reads
    p = card_path(model)
    p.write_text(json.dumps(card, indent=2) + "\n")
    return p
