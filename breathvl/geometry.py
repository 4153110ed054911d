"""Poses, camera intrinsics and rotations: the frozen value types used everywhere.

Frames and units: a :class:`Pose` maps camera coordinates to world (CT)
coordinates in millimetres; camera axes follow OpenCV (x right, y down, z forward).
Pixel coordinates have their origin at the top-left pixel's corner.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]


def _as_rotation(matrix: FloatArray) -> FloatArray:
    m = np.asarray(matrix, dtype=np.float64).reshape(3, 3)
    return m


@dataclass(frozen=True)
class Pose:
    """A rigid camera-to-world transform.

    Attributes:
        rotation: (3, 3) float64, columns are the camera axes in world coordinates.
        position: (3,) float64, camera centre in world (CT) coordinates, mm.
    """

    rotation: FloatArray
    position: FloatArray

    def __post_init__(self) -> None:
        r = _as_rotation(self.rotation)
        p = np.asarray(self.position, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(p))):
            raise ValueError("pose contains non-finite values")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "position", p)

    @staticmethod
    def identity() -> Pose:
        return Pose(np.eye(3), np.zeros(3))

    @staticmethod
    def from_matrix(matrix: FloatArray) -> Pose:
        """From a (4, 4) camera-to-world homogeneous matrix."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"pose matrix must be 4x4, got {m.shape}")
        return Pose(m[:3, :3], m[:3, 3])

    @staticmethod
    def from_quaternion(position: FloatArray, quaternion_wxyz: FloatArray) -> Pose:
        """From a position (mm) and a unit quaternion (w, x, y, z); it is normalized."""
        w, x, y, z = np.asarray(quaternion_wxyz, dtype=np.float64).reshape(4)
        rot = Rotation.from_quat([x, y, z, w]).as_matrix()
        return Pose(rot, np.asarray(position, dtype=np.float64))

    @staticmethod
    def look_at(position: FloatArray, forward: FloatArray, up_hint: FloatArray,
                roll: float = 0.0) -> Pose:
        """A camera at ``position`` whose optical axis (+z) points along ``forward``.

        ``up_hint`` is a world direction that should appear as image-up (-y) before
        ``roll`` (radians, about the optical axis, positive turns the image clockwise).
        """
        z = np.asarray(forward, dtype=np.float64)
        z = z / np.linalg.norm(z)
        up = np.asarray(up_hint, dtype=np.float64)
        y = -(up - np.dot(up, z) * z)
        ny = np.linalg.norm(y)
        if ny < 1e-9:  # up hint parallel to forward: pick any perpendicular
            alt = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
            y = -(alt - np.dot(alt, z) * z)
            ny = np.linalg.norm(y)
        y = y / ny
        x = np.cross(y, z)
        rot = np.column_stack([x, y, z])
        if roll:
            rot = rot @ Rotation.from_rotvec([0.0, 0.0, roll]).as_matrix()
        return Pose(rot, np.asarray(position, dtype=np.float64))

    @property
    def matrix(self) -> FloatArray:
        """(4, 4) camera-to-world homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.position
        return m

    @property
    def quaternion_wxyz(self) -> FloatArray:
        """(4,) unit quaternion (w, x, y, z) with w >= 0."""
        x, y, z, w = Rotation.from_matrix(self.rotation).as_quat()
        q = np.array([w, x, y, z])
        return -q if q[0] < 0 else q

    @property
    def quaternion_wxyz_as_computed(self) -> FloatArray:
        """(4,) unit quaternion (w, x, y, z) as scipy computes it from the rotation
        matrix, without choosing a sign (w may be negative; ``q`` and ``-q`` are the
        same rotation). The wire sends this one (``services.common.wire.pose_to_proto``);
        :attr:`quaternion_wxyz` is its canonical form."""
        x, y, z, w = Rotation.from_matrix(self.rotation).as_quat()
        return np.array([w, x, y, z])

    @property
    def forward(self) -> FloatArray:
        """Optical axis (camera +z) in world coordinates."""
        return self.rotation[:, 2].copy()

    def inverse_matrix(self) -> FloatArray:
        """(4, 4) world-to-camera matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation.T
        m[:3, 3] = -self.rotation.T @ self.position
        return m

    def world_to_camera(self, points: FloatArray) -> FloatArray:
        """(N, 3) world points, mm -> (N, 3) camera-frame points, mm."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return (p - self.position) @ self.rotation

    def camera_to_world(self, points: FloatArray) -> FloatArray:
        """(N, 3) camera-frame points, mm -> (N, 3) world points, mm."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p @ self.rotation.T + self.position


def rotation_angle(r_a: FloatArray, r_b: FloatArray) -> float:
    """Angle in radians of the relative rotation r_a^T r_b, robust near 0 and pi."""
    rel = np.asarray(r_a).T @ np.asarray(r_b)
    c = (np.trace(rel) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def rotation_angles(r_ref: FloatArray, rotations: FloatArray) -> FloatArray:
    """(N,) angles in radians of ``r_ref^T R`` for (N, 3, 3) ``rotations``: the
    :func:`rotation_angle` of each, for many at once (the trace as the sum of the
    elementwise product, without forming the products; the last bits may differ)."""
    rot = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    c = (np.einsum("jk,njk->n", np.asarray(r_ref, dtype=np.float64), rot) - 1.0) / 2.0
    return np.asarray(np.arccos(np.clip(c, -1.0, 1.0)))


LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
"""The 4×4 change of patient frame from LPS (DICOM, ITK) to RAS (3D Slicer's scene)
and back (it is its own inverse): x and y flip."""


def to_ras(matrix: FloatArray, orientation: str | None) -> FloatArray:
    """A (4, 4) transform into the patient frame ``orientation`` ("RAS" or "LPS"),
    as a transform into RAS: ``LPS_TO_RAS @ matrix`` for LPS, unchanged for RAS.
    Points too: a (N, 3) array of LPS points maps with the same flip (use
    :func:`points_to_ras`). Raises ValueError for another or an unknown
    orientation (None: the map does not say, and guessing would mirror it)."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"a transform is 4x4, got {m.shape}")
    if orientation == "RAS":
        return m.copy()
    if orientation == "LPS":
        return LPS_TO_RAS @ m
    raise ValueError(f"the map's patient frame is {orientation!r}: RAS or LPS is needed to "
                     "convert to RAS (set 'orientation' in its centerline.json)")


def points_to_ras(points: FloatArray, orientation: str | None) -> FloatArray:
    """(N, 3) points (mm) in ``orientation`` as RAS points; ValueError as
    :func:`to_ras`."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    flip = to_ras(np.eye(4), orientation)[:3, :3]
    return p @ flip.T


@dataclass(frozen=True)
class Intrinsics:
    """A calibrated pinhole camera with OpenCV distortion.

    Attributes:
        fx, fy: focal lengths, pixels.
        cx, cy: principal point, pixels, origin at the top-left pixel's corner
            (the image centre of a W x H image is (W/2, H/2)).
        width, height: image size, pixels.
        distortion: OpenCV coefficients (k1, k2, p1, p2, k3); zeros = none.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, float, float, float, float] = field(
        default=(0.0, 0.0, 0.0, 0.0, 0.0))

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        d = tuple(float(v) for v in self.distortion)
        if len(d) != 5:
            raise ValueError(f"distortion needs 5 coefficients (k1 k2 p1 p2 k3), got {len(d)}")
        object.__setattr__(self, "distortion", d)

    @staticmethod
    def default_bronchoscope() -> Intrinsics:
        """A 200x200 scope with fx = fy = 127 px (about 76 degrees across), no distortion."""
        return Intrinsics(fx=127.0, fy=127.0, cx=100.0, cy=100.0, width=200, height=200)

    @property
    def K(self) -> FloatArray:  # noqa: N802 - the conventional name
        """(3, 3) camera matrix in corner-origin pixel coordinates."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(abs(v) > 0 for v in self.distortion)

    def project(self, points_cam: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Project camera-frame points to pixels.

        Args:
            points_cam: (N, 3) points in the camera frame, mm.
        Returns:
            (N, 2) pixel coordinates (x, y), corner origin, with distortion applied;
            (N,) bool, True where the point is in front of the camera (z > 0).
        """
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        front = z > 1e-9
        zs = np.where(front, z, 1.0)
        x = p[:, 0] / zs
        y = p[:, 1] / zs
        if self.has_distortion:
            k1, k2, p1, p2, k3 = self.distortion
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = xd, yd
        uv = np.column_stack([self.fx * x + self.cx, self.fy * y + self.cy])
        return uv, front

    def in_image(self, uv: FloatArray) -> NDArray[np.bool_]:
        """(N,) True where pixel coordinates fall inside [0, W) x [0, H)."""
        uv = np.asarray(uv).reshape(-1, 2)
        return (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)

    def pixel_rays(self) -> FloatArray:
        """(H*W, 3) unit ray directions in the camera frame through each pixel centre,
        row-major, ignoring distortion."""
        xs = (np.arange(self.width) + 0.5 - self.cx) / self.fx
        ys = (np.arange(self.height) + 0.5 - self.cy) / self.fy
        gx, gy = np.meshgrid(xs, ys)
        d = np.stack([gx, gy, np.ones_like(gx)], axis=-1).reshape(-1, 3)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def resized(self, width: int, height: int) -> Intrinsics:
        """The same camera seen at another image size (pixels scale, corner origin
        kept), without distortion: for low-resolution work on undistorted images."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy,
                          width=width, height=height)

    def vignetting(self, strength: float) -> NDArray[np.float32]:
        """(H, W) relative illumination of the optics at each pixel centre:
        ``(1 - strength) + strength · cos⁴θ`` (θ the ray's angle to the optical axis;
        0 = none, 1 = the full cos⁴ fall-off), ignoring distortion."""
        cos = self.pixel_rays()[:, 2].reshape(self.height, self.width)
        return ((1.0 - strength) + strength * cos ** 4).astype(np.float32)

    def to_dict(self) -> dict[str, object]:
        return {"K": self.K.tolist(), "distortion": list(self.distortion),
                "width": self.width, "height": self.height}

    @staticmethod
    def from_dict(d: dict[str, object]) -> Intrinsics:
        K = np.asarray(d["K"], dtype=np.float64)  # noqa: N806
        dist = tuple(float(v) for v in d.get("distortion", [0.0] * 5))  # type: ignore[attr-defined]
        return Intrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]),
                          cy=float(K[1, 2]), width=int(d["width"]),  # type: ignore[call-overload]
                          height=int(d["height"]), distortion=dist)  # type: ignore[call-overload,arg-type]


def einsum_sum3(p0: FloatArray, p1: FloatArray, p2: FloatArray) -> FloatArray:
    """``p0 + p1 + p2``, added as numpy's einsum adds a three-term reduction over a
    contiguous axis: ``(p0 + p2) + p1``. Code that replaces such an einsum by the
    products of each coordinate keeps its bits with it (tests/unit/test_depth_render.py,
    tests/unit/test_airway_tree_search.py). Over a strided axis einsum adds in order
    instead (``rot[:, :, 2]``, ``"ij,njk->nik"``): not for those."""
    return (p0 + p2) + p1


def rotate_rays(rotations: FloatArray, rays: FloatArray) -> FloatArray:
    """(N, M, 3): each of M camera-frame ``rays`` (M, 3) turned by each of N
    ``rotations`` (N, 3, 3), ``R @ ray``.

    Bit for bit ``np.einsum("nij,mj->nmi", rotations, rays)``, which this replaced,
    at a fifth of its time.
    """
    r = rotations[:, None, :, :]
    return einsum_sum3(*(r[..., j] * rays[None, :, None, j] for j in range(3)))
