"""The vision tower's pretraining labels, from the compact answers by hand."""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("torch", reason="the vlm extra is not installed: pip install -e '.[vlm]'")

from breathvl.vlm.records import VqaSample  # noqa: E402
from breathvl.vlm.vision import DEGRADATIONS, vision_targets  # noqa: E402


def _sample(answer: str) -> VqaSample:
    return VqaSample("c/1", Path("x.jpg"), "", "", answer, (), "c", 1)


def test_targets_put_lumens_in_their_patch_and_read_branch_depth_and_degradations() -> None:
    a = ('{"branch":"RMB","insertion_depth":0.3,"landmarks":[{"name":"RUL","x":0,"y":0},'
         '{"name":"RIB","x":448,"y":240}],"description":"motion blur, fluid"}')
    b = '{"branch":"Trachea","insertion_depth":1.0,"landmarks":[],"description":"clear view"}'
    t = vision_targets([_sample(a), _sample(b)], grid=8)
    assert t.branch_names == ("RMB", "Trachea") and t.branch.tolist() == [0, 1]
    assert t.depth.tolist() == [3, 10]
    # 448 px / 8 = 56 px a patch: (0, 0) -> patch (0, 0); (448, 240) -> column 7, row 4
    assert t.lumens[0].nonzero().tolist() == [[0, 0], [4, 7]]
    assert t.lumens[1].sum() == 0
    assert t.degradations[0].tolist() == [float(d in ("motion blur", "fluid"))
                                          for d in DEGRADATIONS]
    assert t.degradations[1].sum() == 0
