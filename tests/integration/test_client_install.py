"""The client installs alone on a navigation UI's machine: ``pip install
./clients/python`` into a fresh virtual environment (and the wheels ``make dist``
builds) brings the wire package along and none of the library's heavy
dependencies, and ``breathvl-client`` runs there.

These tests need a package index (pip's configured one, or PyPI); they are skipped
when pip cannot reach one, and fail for anything else. Each takes under a minute
with a warm pip cache.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
FORBIDDEN = ("trimesh", "scipy", "onnxruntime", "pyrender", "torch", "matplotlib", "nibabel",
             "embreex", "scikit-image", "pydantic", "breathvl")
"""Distributions the client must not pull (``breathvl``: the library itself)."""
NO_INDEX = re.compile(r"NewConnectionError|Network is unreachable|Temporary failure in name "
                      r"resolution|Could not find a version that satisfies the requirement "
                      r"(setuptools|wheel)")


def _run(args: list[str | Path], cwd: Path, env: dict[str, str] | None = None,
         timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """``args`` run in ``cwd`` without PYTHONPATH (nothing of this checkout on the
    path: pip would take its folders for installed packages)."""
    env = {k: v for k, v in (os.environ if env is None else env).items() if k != "PYTHONPATH"}
    return subprocess.run([str(a) for a in args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env=env)


def _pip_install(venv: Path, cwd: Path, *what: str | Path) -> None:
    res = _run([venv / "bin" / "python", "-m", "pip", "install", "-q",
                "--disable-pip-version-check", *what], cwd)
    if res.returncode != 0 and NO_INDEX.search(res.stdout + res.stderr):
        pytest.skip(f"pip reaches no package index: {res.stderr.strip().splitlines()[-1]}")
    assert res.returncode == 0, res.stdout + res.stderr


def _fresh_venv(path: Path) -> Path:
    """A virtual environment of this interpreter's Python, without its packages."""
    res = _run([sys.executable, "-m", "venv", path], path.parent)
    assert res.returncode == 0, res.stderr
    return path


def _check_the_client_runs_alone(venv: Path, cwd: Path) -> None:
    listed = _run([venv / "bin" / "python", "-m", "pip", "list", "--format=json",
                   "--disable-pip-version-check"], cwd)
    names = {d["name"].lower().replace("_", "-") for d in json.loads(listed.stdout)}
    assert {"breathvl-client", "breathvl-wire"} <= names, listed.stdout
    assert not names & set(FORBIDDEN), f"pulled {sorted(names & set(FORBIDDEN))}"
    helped = _run([venv / "bin" / "breathvl-client", "--help"], cwd, timeout=60)
    assert helped.returncode == 0 and "track" in helped.stdout, helped.stderr
    code = ("import sys, breathvl_client.grpc_track, breathvl_client.commands; "
            "print(sorted({m.split('.')[0] for m in sys.modules if 'breathvl' in m}))")
    imported = _run([venv / "bin" / "python", "-c", code], cwd, timeout=60)
    assert imported.returncode == 0, imported.stderr
    assert imported.stdout.split() == ["['breathvl_client',", "'breathvl_wire']"]


def test_pip_install_of_the_client_folder_works_alone(tmp_path: Path) -> None:
    venv = _fresh_venv(tmp_path / "venv")
    _pip_install(venv, tmp_path, REPO / "clients" / "python")
    _check_the_client_runs_alone(venv, tmp_path)


def test_the_wheels_install_alone_and_the_client_names_the_wire_package(tmp_path: Path
                                                                        ) -> None:
    dist = tmp_path / "dist"
    for folder, env in ((REPO / "protos" / "python", {}),
                        (REPO / "clients" / "python",
                         {"BREATHVL_WIRE_REQUIREMENT": "breathvl-wire==0.1.0"})):
        res = _run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--disable-pip-version-check", "--wheel-dir", dist, folder], tmp_path,
                   {**os.environ, **env})
        if res.returncode != 0 and NO_INDEX.search(res.stdout + res.stderr):
            pytest.skip("pip reaches no package index")
        assert res.returncode == 0, res.stdout + res.stderr
    wheels = sorted(p.name for p in dist.iterdir())
    assert [w.split("-")[0] for w in wheels] == ["breathvl_client", "breathvl_wire"]
    venv = _fresh_venv(tmp_path / "venv")
    _pip_install(venv, tmp_path, *sorted(dist.iterdir()))
    meta = _run([venv / "bin" / "python", "-c", "from importlib.metadata import requires; "
                 "print(requires('breathvl-client'))"], tmp_path)
    assert "'breathvl-wire==0.1.0'" in meta.stdout and "file:" not in meta.stdout
    _check_the_client_runs_alone(venv, tmp_path)
