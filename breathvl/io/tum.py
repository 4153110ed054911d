"""TUM trajectory files: one line per pose, ``t tx ty tz qx qy qz qw``.

Poses are camera-to-world (CT), translation in mm, t in seconds. Lines starting
with ``#`` are comments. This is the format ``evo`` reads.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from breathvl.errors import InvalidCase
from breathvl.geometry import Pose
from breathvl.io.text import read_utf8
from breathvl_wire import records
from breathvl_wire.records import TUM_HEADER

__all__ = ["TUM_HEADER", "read_tum", "tum_line", "write_tum"]


def write_tum(path: str | Path, timestamps: Sequence[float] | NDArray[np.float64],
              poses: Sequence[Pose]) -> None:
    """Write poses with their timestamps (s) to ``path``."""
    if len(timestamps) != len(poses):
        raise ValueError(f"{len(timestamps)} timestamps for {len(poses)} poses")
    lines = [TUM_HEADER]
    lines += [tum_line(t, pose) for t, pose in zip(timestamps, poses, strict=True)]
    Path(path).write_text("\n".join(lines) + "\n")


def tum_line(t: float, pose: Pose) -> str:
    """One pose as a line of a TUM file (no newline), as :func:`write_tum` writes it
    (the format is :func:`breathvl_wire.records.tum_line`'s, which the client writes
    too)."""
    return records.tum_line(t, pose.position, pose.quaternion_wxyz)


def read_tum(path: str | Path) -> tuple[NDArray[np.float64], list[Pose]]:
    """Read a TUM file. Returns (N,) timestamps (s) and N poses.

    Raises:
        InvalidCase: when a line does not hold 8 numbers or a quaternion is zero.
    """
    p = Path(path)
    if not p.is_file():
        raise InvalidCase(f"trajectory file {p} does not exist")
    ts: list[float] = []
    poses: list[Pose] = []
    for lineno, line in enumerate(read_utf8(p, InvalidCase).splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise InvalidCase(f"{p}:{lineno}: not a number in {s!r}") from None
        if len(vals) != 8:
            raise InvalidCase(f"{p}:{lineno}: expected 8 values 't tx ty tz qx qy qz qw', "
                              f"got {len(vals)}")
        q = np.array([vals[7], vals[4], vals[5], vals[6]])
        if not np.all(np.isfinite(vals)) or np.linalg.norm(q) < 1e-9:
            raise InvalidCase(f"{p}:{lineno}: non-finite value or zero quaternion")
        ts.append(vals[0])
        poses.append(Pose.from_quaternion(np.asarray(vals[1:4]), q / np.linalg.norm(q)))
    return np.asarray(ts, dtype=np.float64), poses
