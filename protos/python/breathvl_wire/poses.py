"""Camera-to-CT poses on the wire (``Pose`` in common.proto): mm, the position and
the rotation's unit quaternion (w, x, y, z), and the rotation matrix itself
(``rotation``, row-major, so that a pose crosses the wire bit for bit).

:func:`pose_to_proto` takes plain values (the quaternion as the sender computed it
from the matrix); :func:`pose_from_proto` checks what comes off the wire and gives a
:class:`WirePose`. The library's ``Pose`` conversions are the services' (they
compute quaternions with scipy).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from breathvl_wire.v1 import common_pb2 as pb

FloatArray = NDArray[np.float64]

ROTATION_TOLERANCE = 1e-6
"""Largest |RᵀR - I| and |det R - 1| of a ``rotation`` the wire takes as it is."""


def pose_to_proto(rotation: FloatArray, position: Sequence[float] | FloatArray,
                  quaternion_wxyz: Sequence[float] | FloatArray) -> pb.Pose:
    """A pose: (3, 3) rotation, (3,) position (mm) and the rotation's unit quaternion
    (w, x, y, z) as computed from it (any sign)."""
    w, x, y, z = (float(v) for v in quaternion_wxyz)
    p = [float(v) for v in np.asarray(position, dtype=np.float64).reshape(3)]
    return pb.Pose(position=pb.Vec3(x=p[0], y=p[1], z=p[2]),
                   orientation=pb.Quaternion(w=w, x=x, y=y, z=z),
                   rotation=np.asarray(rotation, dtype=np.float64).ravel().tolist())


def check_rotation(values: Sequence[float], position: FloatArray) -> FloatArray:
    """The (3, 3) rotation of a ``rotation`` field; ValueError unless it is 9 finite
    values of a rotation matrix (within :data:`ROTATION_TOLERANCE`) and the
    position is finite."""
    rot = np.array(values, dtype=np.float64)
    if rot.shape != (9,) or not (np.all(np.isfinite(rot)) and np.all(np.isfinite(position))):
        raise ValueError("pose rotation needs 9 finite values (row-major 3x3) and a "
                         "finite position")
    rot = rot.reshape(3, 3)
    if np.abs(rot.T @ rot - np.eye(3)).max() > ROTATION_TOLERANCE or \
            abs(np.linalg.det(rot) - 1.0) > ROTATION_TOLERANCE:
        raise ValueError("pose rotation is not a rotation matrix")
    return rot


def check_rotations(rot: FloatArray, pos: FloatArray) -> None:
    """:func:`check_rotation` of (N, 3, 3) rotations and (N, 3) positions in one
    numpy call each; ValueError as it."""
    if not (np.all(np.isfinite(rot)) and np.all(np.isfinite(pos))):
        raise ValueError("pose rotation needs 9 finite values (row-major 3x3) and a "
                         "finite position")
    gram = np.einsum("nji,njk->nik", rot, rot)
    if np.abs(gram - np.eye(3)).max() > ROTATION_TOLERANCE or \
            np.abs(np.linalg.det(rot) - 1.0).max() > ROTATION_TOLERANCE:
        raise ValueError("pose rotation is not a rotation matrix")


def unit_quaternion(msg: pb.Pose) -> tuple[float, float, float, float]:
    """The pose's quaternion (w, x, y, z), normalized; ValueError for a non-finite
    position or quaternion or a zero quaternion. (The norm is summed in (x, y, z, w)
    order, as it always was: the rotations are bit-identical to earlier releases.)"""
    o = msg.orientation
    p = (msg.position.x, msg.position.y, msg.position.z)
    q = np.array([o.x, o.y, o.z, o.w])
    n = float(np.linalg.norm(q))
    if not (np.all(np.isfinite(q)) and all(math.isfinite(v) for v in p)) or n < 1e-9:
        raise ValueError("pose needs a finite position and a non-zero quaternion")
    x, y, z, w = (float(v) for v in q / n)
    return w, x, y, z


def quaternion_to_matrix(quaternion_wxyz: Sequence[float] | FloatArray) -> FloatArray:
    """The (3, 3) rotation of a quaternion (w, x, y, z), normalized first (scipy's
    ``Rotation.from_quat(...).as_matrix()`` formula)."""
    w, x, y, z = np.asarray(quaternion_wxyz, dtype=np.float64).reshape(4)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 0.0:
        raise ValueError("a rotation needs a non-zero quaternion")
    x, y, z, w = x / n, y / n, z / n, w / n
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array([[x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
                     [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
                     [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2]], dtype=np.float64)


@dataclass(frozen=True)
class WirePose:
    """A pose as it came off the wire.

    Attributes:
        rotation: (3, 3) float64, camera axes in CT coordinates: the ``rotation``
            sent, exactly, else the quaternion's.
        position: (3,) float64, the camera centre in CT coordinates, mm.
        quaternion_wxyz: (4,) the unit quaternion (w, x, y, z) of ``rotation``: as
            sent when the rotation was sent (the sender computed it from that
            matrix), else the one sent, normalized.
        exact: whether ``rotation`` is the matrix sent.
    """

    rotation: FloatArray
    position: FloatArray
    quaternion_wxyz: FloatArray
    exact: bool

    @property
    def matrix(self) -> FloatArray:
        """(4, 4) camera-to-CT homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.position
        return m

    @property
    def canonical_quaternion(self) -> FloatArray:
        """(4,) the unit quaternion (w, x, y, z) with w >= 0 (what a TUM file holds)."""
        q = self.quaternion_wxyz
        return -q if q[0] < 0 else q


def pose_from_proto(msg: pb.Pose) -> WirePose:
    """The pose of a ``Pose``: the ``rotation`` matrix when sent (exactly), else the
    normalized quaternion's.

    Raises ValueError for a non-finite position or quaternion, a zero quaternion, or
    a ``rotation`` that is not 9 finite values of a rotation matrix.
    """
    p = np.array([msg.position.x, msg.position.y, msg.position.z], dtype=np.float64)
    if msg.rotation:
        o = msg.orientation
        rot = check_rotation(msg.rotation, p)
        return WirePose(rot, p, np.array([o.w, o.x, o.y, o.z], dtype=np.float64), True)
    q = np.array(unit_quaternion(msg), dtype=np.float64)
    return WirePose(quaternion_to_matrix(q), p, q, False)
