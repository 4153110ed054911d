"""The client's dependencies, for ``pip install ./clients/python`` to work alone.

The client needs the wire package, ``breathvl-wire`` (protos/python in this
repository), which is on no package index. So, when that folder is there, the
client depends on it by a PEP 508 direct reference to it (``breathvl-wire @
file:///.../protos/python``), which pip builds and installs first. A wheel meant to
be installed from a folder of wheels (``make dist``, the Docker image) depends on
it by name instead: set ``BREATHVL_WIRE_REQUIREMENT`` (e.g.
``breathvl-wire==0.1.0``) when building it; so does a build where the folder is
not there.
"""

from __future__ import annotations

import os
from pathlib import Path

from setuptools import setup

WIRE_VERSION = "0.1.0"
WIRE = Path(__file__).resolve().parent.parent.parent / "protos" / "python"

# pinned as in the top-level pyproject.toml
DEPENDENCIES = [
    "numpy==2.4.6",
    "grpcio==1.86.0",
    "protobuf==7.37.0",
    "httpx==0.29.0",
    "tqdm==4.70.1",
    # reads the videos and encodes the frames (JPEG, PNG)
    "opencv-python-headless==5.1.0.95",
    # OpenIGTLink (`track --igtl`: poses into 3D Slicer)
    "pyigtl==0.3.4",
    "crcmod==1.7",
]


def wire_requirement() -> str:
    pinned = os.environ.get("BREATHVL_WIRE_REQUIREMENT", "").strip()
    if pinned:
        return pinned
    if (WIRE / "pyproject.toml").is_file():
        return f"breathvl-wire @ {WIRE.as_uri()}"
    return f"breathvl-wire=={WIRE_VERSION}"


setup(install_requires=[wire_requirement(), *DEPENDENCIES])
