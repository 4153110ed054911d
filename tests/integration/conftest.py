"""Fixtures shared by more than one integration test module."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import trimesh
from fastapi.testclient import TestClient

from breathvl.airway.io import write_centerline, write_mesh
from breathvl.airway.tree import CenterlineTree
from services.gateway.rest import create_app
from tests.stack.rest import make_settings


@pytest.fixture
def y_files(tmp_path: Path, small_mesh: trimesh.Trimesh,
            small_tree: CenterlineTree) -> tuple[Path, Path]:
    """The Y airway of tests/conftest.py as upload files: (airway.ply, centerline.json)."""
    mesh, centerline = tmp_path / "airway.ply", tmp_path / "centerline.json"
    write_mesh(mesh, small_mesh)
    write_centerline(centerline, small_tree)
    return mesh, centerline


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An empty data folder for one REST test module's gateway."""
    return tmp_path_factory.mktemp("data")


@pytest.fixture
def client(redis_url: str, data_dir: Path) -> Iterator[TestClient]:
    """The gateway's REST app on the module's redis and data folder."""
    with TestClient(create_app(make_settings(redis_url, data_dir))) as c:
        yield c


@pytest.fixture
def pid() -> str:
    """A fresh patient id."""
    return f"P-{uuid.uuid4().hex[:12]}"
