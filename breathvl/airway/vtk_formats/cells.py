"""What the VTK readers and writers share: the surface arrays, the triangulation of
polygon and strip cells, index checks, and turning parse failures into
InvalidAirwayMap.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidAirwayMap

Surface = tuple[NDArray[np.float64], NDArray[np.int64]]


def triangulate(conn: NDArray[np.int64], offsets: NDArray[np.int64], strips: bool
                ) -> NDArray[np.int64]:
    """Triangles (F, 3) of cells ``conn[offsets[i]:offsets[i + 1]]``, in cell order.

    Polygons are fanned from their first corner; strip triangle ``j`` is
    ``(s[j], s[j+1], s[j+2])`` for even ``j`` and ``(s[j+1], s[j], s[j+2])`` for odd
    ``j``, so every triangle keeps the strip's orientation. Cells with fewer than three
    vertices give nothing.
    """
    starts, sizes = offsets[:-1], np.diff(offsets)
    if np.any(sizes < 0):
        raise ValueError("cell offsets decrease")
    if len(offsets) and (offsets[0] < 0 or offsets[-1] > len(conn)):
        raise ValueError(f"cell offsets run past the {len(conn)} connectivity entries")
    tris: list[NDArray[np.int64]] = []
    order: list[NDArray[np.int64]] = []  # (cell index, triangle within cell) per triangle
    for k in np.unique(sizes):
        if k < 3:
            continue
        cell_ids = np.flatnonzero(sizes == k)
        cells = conn[starts[cell_ids, None] + np.arange(k)[None, :]]  # (n, k)
        if strips:
            a, b, c = cells[:, :-2].copy(), cells[:, 1:-1].copy(), cells[:, 2:]
            odd = (np.arange(k - 2) % 2 == 1)[None, :].repeat(len(cells), axis=0)
            a[odd], b[odd] = cells[:, 1:-1][odd], cells[:, :-2][odd]
        else:
            a, b, c = np.repeat(cells[:, :1], k - 2, axis=1), cells[:, 1:-1], cells[:, 2:]
        t = np.stack([a, b, c], axis=2).reshape(-1, 3)
        key = np.stack([np.repeat(cell_ids, k - 2), np.tile(np.arange(k - 2), len(cells))], 1)
        if strips:
            keep = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])
            t, key = t[keep], key[keep]
        tris.append(t)
        order.append(key)
    if not tris:
        return np.zeros((0, 3), np.int64)
    t, key = np.concatenate(tris), np.concatenate(order)
    return t[np.lexsort((key[:, 1], key[:, 0]))].astype(np.int64)


def check_indices(points: NDArray[np.float64], faces: NDArray[np.int64]) -> None:
    """Raise ValueError when a triangle refers to a vertex ``points`` lacks."""
    if len(faces) and (faces.min() < 0 or faces.max() >= len(points)):
        bad = int(faces.min()) if faces.min() < 0 else int(faces.max())
        raise ValueError(f"triangle vertex index {bad} out of range 0..{len(points) - 1}")


def as_surface(vertices: NDArray[np.floating], faces: NDArray[np.integer]) -> Surface:
    """``(vertices, faces)`` as (V, 3) float64 and (F, 3) int64; ValueError on
    other shapes."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"expected (V, 3) vertices and (F, 3) faces, got {v.shape} and {f.shape}")
    return v, f


def parse_file(path: str | Path, parse: Callable[[bytes], Surface], what: str) -> Surface:
    """Run ``parse`` on the file's bytes; any parsing failure becomes InvalidAirwayMap."""
    p = Path(path)
    try:
        return parse(p.read_bytes())
    except InvalidAirwayMap:
        raise
    except Exception as e:  # corrupt files raise anything from the parsing
        raise InvalidAirwayMap(f"{p}: cannot read {what}: {e}") from None
