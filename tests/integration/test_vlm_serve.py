"""The shipped VLM served by the real engine: ``breathvl vlm serve`` starts
``transformers serve`` on ``breathvl/vlm/model``, its first line names the model and
the URL, and the ``openai`` backend (exactly as the vlm service uses it) gets valid
answers for 5 frames of a generated phantom, with and without a motion context.

Needs the vlm extra (torch, transformers[serving]), which ``make setup`` installs;
skipped, saying so, without it. About half a minute on 2 cores.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

pytest.importorskip("torch", reason="the vlm extra is not installed: pip install -e '.[vlm]'")
pytest.importorskip("transformers", reason="the vlm extra is not installed: pip install -e "
                                           "'.[vlm]'")

from breathvl.airway.io import load_case_map  # noqa: E402
from breathvl.io.case import read_case  # noqa: E402
from breathvl.semantic.backend import make_backend  # noqa: E402
from breathvl.sim.case import CaseSettings, generate_case  # noqa: E402
from breathvl.vlm.engine import model_id, shipped_model_dir  # noqa: E402
from breathvl.vqa.frames import iter_selected, select_frames  # noqa: E402
from tests.stack.processes import free_port  # noqa: E402

pytestmark = pytest.mark.slow

LINE = re.compile(r"^serving (\S+) at (http://127\.0\.0\.1:\d+/v1)$")


@pytest.fixture(scope="module")
def served() -> Iterator[tuple[str, str]]:
    model = shipped_model_dir()
    assert (model / "model.safetensors").is_file(), f"no shipped model in {model}: make vlm"
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "breathvl.cli", "vlm", "serve", "--port",
                             str(port), "--threads", "2"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        first = proc.stdout.readline().rstrip("\n")
        if not first:
            proc.wait(10)
            pytest.fail(f"breathvl vlm serve printed nothing; stderr: {proc.stderr.read()[-2000:]}"
                        if proc.stderr else "breathvl vlm serve printed nothing")
        m = LINE.match(first)
        assert m, f"first line {first!r}"
        yield m.group(1), m.group(2)
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def case(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("vlm-serve") / "phantom-31"
    generate_case(out, CaseSettings(seed=31, frames=60, fps=5.0, degradations="none"),
                  progress=False)
    return out


def test_the_first_line_names_the_shipped_model_and_its_models_route_lists_it(
        served: tuple[str, str]) -> None:
    name, url = served
    assert name == model_id(shipped_model_dir()) == "breathvl-vlm-1.0.0"
    listed = httpx.get(f"{url}/models", timeout=10).json()["data"]
    assert [m["id"] for m in listed] == [name]


def test_the_openai_backend_gets_valid_answers_from_the_served_model(
        served: tuple[str, str], case: Path) -> None:
    name, url = served
    c = read_case(case)
    amap = load_case_map(c)
    backend = make_backend("openai", amap, c.intrinsics, base_url=url, model=name,
                           timeout_s=30.0)
    frames = select_frames(c, every=10)[:5]
    assert len(frames) == 5
    proposals = []
    for frame, image in iter_selected(c, frames):
        for ctx in (frame.context, None):
            proposals.append(backend.propose(image, frame.index, ctx))
    assert [p.rejected for p in proposals] == [None] * 10, [p.description for p in proposals]
    for p in proposals:
        assert p.backend == "openai" and p.branch in amap.tree
        assert p.insertion_depth is not None and 0.0 <= p.insertion_depth <= 1.0
        assert p.confidence == 0.75  # transformers serve sends no logprobs
        for lm in p.landmarks:
            assert lm.name in amap.tree
            assert 0.0 <= lm.x <= c.intrinsics.width and 0.0 <= lm.y <= c.intrinsics.height
    stats = backend.stats
    assert stats.answers == 10 and stats.rejects == {}
