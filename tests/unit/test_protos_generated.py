"""The generated wire code in protos/python/breathvl_wire/v1 is what `make protos`
(protos/python/generate.py: protoc, then the stubs' imports made relative) makes of
protos/."""

from __future__ import annotations

import filecmp
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
STUBS = REPO / "protos" / "python" / "breathvl_wire" / "v1"


def test_generated_code_is_up_to_date(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, str(REPO / "protos" / "python" / "generate.py"),
                          "--out", str(tmp_path)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    generated = sorted(p.name for p in tmp_path.iterdir() if p.name != "__init__.py")
    committed = sorted(p.name for p in STUBS.iterdir()
                       if p.suffix in (".py", ".pyi") and p.name != "__init__.py")
    assert generated == committed
    stale = [n for n in generated
             if not filecmp.cmp(tmp_path / n, STUBS / n, shallow=False)]
    assert not stale, f"run `make protos`: {stale} differ from protos/"


def test_the_stubs_import_each_other_relatively() -> None:
    """No stub names the proto package as a Python module (``from breathvl.v1
    import ...`` would need a ``breathvl`` package that is not this one)."""
    for p in STUBS.glob("*_pb2*"):
        text = p.read_text(encoding="utf-8")
        assert "from breathvl.v1 import" not in text and "import breathvl.v1" not in text, p
    assert "from . import common_pb2 as" in (STUBS / "tracking_pb2.py").read_text()


def test_the_messages_belong_to_the_stub_modules_and_pickle() -> None:
    """protoc names the messages' module after the protos' package; generate.py
    makes it the module they live in, which pickle imports."""
    import pickle

    from breathvl_wire.v1 import common_pb2, tracking_pb2

    assert tracking_pb2.Frame.__module__ == "breathvl_wire.v1.tracking_pb2"
    assert common_pb2.Pose.__module__ == "breathvl_wire.v1.common_pb2"
    frame = tracking_pb2.Frame(index=3, timestamp=0.2)
    assert pickle.loads(pickle.dumps(frame)) == frame


def test_every_service_has_documented_units() -> None:
    text = (REPO / "protos" / "breathvl" / "v1" / "common.proto").read_text()
    for words in ("millimetres", "camera-to-CT", "(w, x, y, z)", "top-left pixel's corner"):
        assert words in text
