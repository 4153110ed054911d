"""Generate the gRPC stubs of ``breathvl_wire.v1`` from ``protos/breathvl/v1/*.proto``.

``make protos`` runs this (the stubs are committed; tests/unit/test_protos_generated.py
runs it into a temporary folder and fails when the committed ones differ).

protoc names the stubs after the protos' package, ``breathvl.v1``, and has them
import each other as ``from breathvl.v1 import common_pb2``. Here they live in
``breathvl_wire.v1``, so after protoc those imports are rewritten to relative ones
(``from . import common_pb2``), in the ``.py`` and the ``.pyi`` files, as the
``protoletariat`` tool does (it requires protobuf < 6; this project pins 7), and
the module name protoc gives the message classes (``__module__``, which pickle
follows) is made ``breathvl_wire.v1.*``. The .proto files, their package and the
gRPC method names on the wire do not change.

    python protos/python/generate.py [--out FOLDER]   (default: breathvl_wire/v1 here)
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
PROTOS = HERE.parent  # protos/: the include root (protos/breathvl/v1/*.proto)
PACKAGE = "breathvl/v1"
STUBS = HERE / "breathvl_wire" / "v1"
GENERATED = ("*_pb2.py", "*_pb2.pyi", "*_pb2_grpc.py")
_ABSOLUTE = re.compile(r"^from breathvl\.v1 import ", re.MULTILINE)
_MODULE = re.compile(r"(BuildTopDescriptorsAndMessages\(DESCRIPTOR, )'breathvl\.v1\.")


def relative_imports(text: str) -> str:
    """``from breathvl.v1 import x_pb2 as y`` -> ``from . import x_pb2 as y``, and
    the messages' module ``breathvl.v1.x_pb2`` -> ``breathvl_wire.v1.x_pb2``."""
    return _MODULE.sub(r"\1'breathvl_wire.v1.", _ABSOLUTE.sub("from . import ", text))


def generate(out: Path) -> list[Path]:
    """Write the stubs into ``out`` (stale generated files there removed); returns them."""
    protos = sorted(str(p.relative_to(PROTOS)) for p in (PROTOS / PACKAGE).glob("*.proto"))
    with tempfile.TemporaryDirectory() as tmp:
        res = subprocess.run([sys.executable, "-m", "grpc_tools.protoc", "-I", str(PROTOS),
                              f"--python_out={tmp}", f"--grpc_python_out={tmp}",
                              f"--pyi_out={tmp}", *protos], capture_output=True, text=True)
        if res.returncode != 0:
            raise SystemExit(f"protoc failed:\n{res.stderr}")
        out.mkdir(parents=True, exist_ok=True)
        for pattern in GENERATED:
            for old in out.glob(pattern):
                old.unlink()
        written = []
        for src in sorted((Path(tmp) / PACKAGE).iterdir()):
            text = relative_imports(src.read_text(encoding="utf-8"))
            if "breathvl.v1 import" in text or "import breathvl.v1" in text:
                raise SystemExit(f"{src.name}: an import of breathvl.v1 was left absolute")
            (out / src.name).write_text(text, encoding="utf-8")
            written.append(out / src.name)
    init = out / "__init__.py"
    if out != STUBS and not init.exists():
        shutil.copy(STUBS / "__init__.py", init)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=STUBS, help="folder for the stubs")
    args = parser.parse_args(argv)
    for p in generate(args.out):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
