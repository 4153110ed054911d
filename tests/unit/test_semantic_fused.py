"""The ``atlas+openai`` backend: the atlas's posterior times the VLM's answer."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from breathvl.errors import BackendUnavailable
from breathvl.semantic.context import MotionContext
from breathvl.semantic.fused import NAME, FusedBackend, fuse
from breathvl.semantic.proposal import POSTERIOR_FLOOR, ProposedLandmark, SemanticProposal

NAMES = ("Trachea", "RMB", "LMB", "RUL", "RIB")


def _atlas(post: dict[str, float], frame: int = 7) -> SemanticProposal:
    best = max(post, key=lambda n: post[n])
    return SemanticProposal(branch=best, insertion_depth=0.3,
                            landmarks=(ProposedLandmark("RUL", 10.0, 20.0),),
                            description="atlas", confidence=post[best], frame=frame,
                            latency_ms=20.0, backend="atlas", branch_posterior=post,
                            branch_insertion_depth={n: 0.1 * (i + 1)
                                                    for i, n in enumerate(post)})


def _vlm(branch: str | None, confidence: float = 0.75, rejected: str | None = None,
         frame: int = 7) -> SemanticProposal:
    return SemanticProposal(branch=branch, insertion_depth=0.9, landmarks=(),
                            description="motion blur", confidence=confidence, frame=frame,
                            latency_ms=80.0, backend="openai", rejected=rejected)


def test_fuse_is_the_normalized_product_worked_by_hand() -> None:
    atlas = _atlas({"RMB": 0.6, "LMB": 0.4})
    # the VLM says LMB at 0.75: L = 0.75 on LMB, 0.25 / 4 = 0.0625 elsewhere; weight 1
    got = fuse(atlas, _vlm("LMB"), NAMES, 1.0)
    f = POSTERIOR_FLOOR
    raw = {"Trachea": f * 0.0625, "RMB": 0.6 * 0.0625, "LMB": 0.4 * 0.75,
           "RUL": f * 0.0625, "RIB": f * 0.0625}
    total = sum(raw.values())
    assert got.branch == "LMB"
    assert got.confidence == pytest.approx(raw["LMB"] / total)
    assert got.branch_posterior is not None
    assert got.branch_posterior["RMB"] == pytest.approx(raw["RMB"] / total)
    assert set(got.branch_posterior) == {n for n, v in raw.items() if v / total >= f}
    # the atlas's depth for the branch, its landmarks; the VLM's description
    assert got.insertion_depth == pytest.approx(0.2)
    assert got.landmarks == atlas.landmarks and got.description == "motion blur"
    assert got.backend == NAME and got.frame == 7


def test_weight_zero_is_the_atlas_and_a_small_weight_tempers_the_vlm() -> None:
    atlas = _atlas({"RMB": 0.6, "LMB": 0.4})
    alone = fuse(atlas, _vlm("LMB"), NAMES, 0.0)
    assert alone.branch == "RMB"
    assert alone.confidence == pytest.approx(0.6 / (1.0 + 3 * POSTERIOR_FLOOR))
    # 0.25: the VLM's 12 to 1 becomes 1.86 to 1, not enough against 0.6 / 0.4 ... almost
    tempered = fuse(atlas, _vlm("LMB"), NAMES, 0.25)
    ratio = (0.75 / 0.0625) ** 0.25 * 0.4 / 0.6
    assert tempered.branch == ("LMB" if ratio > 1 else "RMB")
    assert tempered.branch_posterior is not None
    assert tempered.branch_posterior["LMB"] / tempered.branch_posterior["RMB"] == \
        pytest.approx(ratio)


class _Fake:
    def __init__(self, answer: SemanticProposal, name: str) -> None:
        self.answer, self.name = answer, name
        self.threads: list[str] = []
        self.contexts: list[MotionContext | None] = []

    def propose(self, frame: np.ndarray, frame_index: int,
                context: MotionContext | None) -> SemanticProposal:
        self.threads.append(threading.current_thread().name)
        self.contexts.append(context)
        return self.answer


FRAME = np.zeros((8, 8, 3), np.uint8)


def test_the_backend_asks_both_the_vlm_in_a_thread_of_its_own() -> None:
    atlas, vlm = _Fake(_atlas({"RMB": 0.6, "LMB": 0.4}), "atlas"), _Fake(_vlm("LMB"), "openai")
    b = FusedBackend(atlas, vlm, NAMES, 1.0)
    ctx = MotionContext(("Trachea", "RMB"))
    try:
        p = b.propose(FRAME, 7, ctx)
    finally:
        b.close()
    assert p.branch == "LMB" and p.backend == NAME and p.rejected is None
    assert atlas.contexts == [ctx] and vlm.contexts == [ctx]
    assert vlm.threads[0].startswith("fused-vlm") and atlas.threads[0] == \
        threading.current_thread().name
    assert p.latency_ms >= 0.0


@pytest.mark.parametrize(("atlas_ok", "vlm_ok", "branch", "note"), [
    (True, False, "RMB", "atlas only: vlm server_unavailable"),
    (False, True, "LMB", "vlm only: atlas bad_frame"),
], ids=["vlm-rejected", "atlas-rejected"])
def test_one_side_answering_is_the_answer_with_the_other_sides_reason(
        atlas_ok: bool, vlm_ok: bool, branch: str, note: str) -> None:
    atlas = _atlas({"RMB": 0.6, "LMB": 0.4}) if atlas_ok else \
        SemanticProposal.rejection("bad_frame", 7, 1.0, "atlas")
    vlm = _vlm("LMB") if vlm_ok else _vlm(None, rejected="server_unavailable")
    b = FusedBackend(_Fake(atlas, "atlas"), _Fake(vlm, "openai"), NAMES)
    try:
        p = b.propose(FRAME, 7, None)
    finally:
        b.close()
    assert p.branch == branch and p.backend == NAME and note in p.description


def test_neither_answering_is_a_rejection_and_a_bad_weight_is_refused() -> None:
    b = FusedBackend(_Fake(SemanticProposal.rejection("bad_frame", 7, 1.0, "atlas"), "atlas"),
                     _Fake(_vlm(None, rejected="timeout"), "openai"), NAMES)
    try:
        p = b.propose(FRAME, 7, None)
    finally:
        b.close()
    assert p.rejected == "timeout" and p.branch is None and "atlas: bad_frame" in p.description
    with pytest.raises(BackendUnavailable, match="vlm_weight"):
        FusedBackend(b.atlas, b.vlm, NAMES, 1.5)
