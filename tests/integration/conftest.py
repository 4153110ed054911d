"""Fixtures shared by more than one integration test module."""

from __future__ import annotations

from pathlib import Path

import pytest
import trimesh

from breathvl.airway.io import write_centerline, write_mesh
from breathvl.airway.tree import CenterlineTree


@pytest.fixture
def y_files(tmp_path: Path, small_mesh: trimesh.Trimesh,
            small_tree: CenterlineTree) -> tuple[Path, Path]:
    """The Y airway of tests/conftest.py as upload files: (airway.ply, centerline.json)."""
    mesh, centerline = tmp_path / "airway.ply", tmp_path / "centerline.json"
    write_mesh(mesh, small_mesh)
    write_centerline(centerline, small_tree)
    return mesh, centerline
