"""Bronchoscopy frames rendered from inside an airway mesh (pyrender, offscreen).

The renderer is deferred: pyrender rasterizes the inverted mesh once per frame
with its vertex normals as flat colours (normals pointing into the lumen) and
its depth buffer; the shading is then computed per pixel in numpy:

* a point light at the camera centre with inverse-square fall-off,
* wet mucosa: Lambertian albedo plus a Blinn-Phong specular lobe (light and
  viewer coincide, so the half vector is the light direction),
* albedo from a solid (3D) procedural texture evaluated at each pixel's surface
  point: pink-red mucosa with low-frequency mottling and a network of thin
  vessels (zero-crossings of band-passed noise), so frames are never uniform,
* vignetting (cos^4 of the field angle, softened), a filmic tone curve with a
  gain (the scope's exposure), gamma 2.2 and a little sensor noise.

The offscreen platform is EGL unless ``PYOPENGL_PLATFORM`` says otherwise
(``osmesa`` needs PyOpenGL 3.1.10). Depth is z-depth along the optical axis, mm,
0 where no surface is hit; it is ray-cast (Embree) through each pixel centre rather
than read from the GL depth buffer, because pyrender resolves its 4x multisampled
depth to an arbitrary sample, which puts up to half a pixel of position noise (about
0.5 % of depth on walls seen at grazing angles) into the ground truth.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy import ndimage

from breathvl.airway.deformable_raycast import DeformableRayCaster
from breathvl.airway.raycast import CastsRays, RayCaster, z_depth_image
from breathvl.errors import RenderingUnavailable
from breathvl.geometry import Intrinsics, Pose

FloatArray = NDArray[np.float64]
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL camera axes


def _import_pyrender():  # type: ignore[no-untyped-def]
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if not hasattr(np, "infty"):
        np.infty = np.inf  # type: ignore[attr-defined]  # pyrender 0.1.45 uses it
    try:
        import pyrender
    except Exception as e:  # noqa: BLE001 - OpenGL import errors vary by platform
        raise RenderingUnavailable(
            f"cannot import pyrender with PYOPENGL_PLATFORM={os.environ['PYOPENGL_PLATFORM']}: "
            f"{e}; install Mesa (make setup) or set PYOPENGL_PLATFORM=osmesa") from None
    return pyrender


_OFFSCREEN: dict[tuple[int, int], object] = {}


def _offscreen(pyrender, width: int, height: int):  # type: ignore[no-untyped-def]
    """One OffscreenRenderer per image size for the whole process.

    pyrender's EGL platform terminates the process-wide EGL display when any
    OffscreenRenderer is deleted, which breaks every other live renderer; so GL
    contexts are shared and kept until the process exits.
    """
    key = (width, height)
    if key not in _OFFSCREEN:
        try:
            _OFFSCREEN[key] = pyrender.OffscreenRenderer(width, height)
        except Exception as e:  # noqa: BLE001
            raise RenderingUnavailable(
                f"cannot start offscreen OpenGL ({os.environ.get('PYOPENGL_PLATFORM')}): {e}; "
                "install Mesa's EGL/OSMesa (make setup)") from None
    return _OFFSCREEN[key]


@dataclass(frozen=True)
class Appearance:
    """How the airway wall looks. Colours are linear RGB in [0, 1].

    Attributes:
        mucosa: base albedo of the wall.
        mucosa_dark: albedo of the darker mottling.
        vessel: albedo of the vessels.
        vessel_width: half width of a vessel in noise units (larger = thicker).
        vessel_scale: correlation length of the vessel network, mm.
        specular: strength of the wet specular lobe.
        shininess: Blinn-Phong exponent of the specular lobe.
        vignetting: 0 = none, 1 = full cos^4 fall-off.
        noise: standard deviation of additive sensor noise (fraction of full scale).
        texture_seed: seed of the solid texture.
    """

    mucosa: tuple[float, float, float] = (0.80, 0.36, 0.30)
    mucosa_dark: tuple[float, float, float] = (0.62, 0.22, 0.19)
    vessel: tuple[float, float, float] = (0.45, 0.08, 0.07)
    vessel_width: float = 0.10
    vessel_scale: float = 1.6
    specular: float = 0.55
    shininess: float = 60.0
    vignetting: float = 0.7
    noise: float = 0.008
    texture_seed: int = 0


class SolidTexture:
    """Periodic 3D noise fields sampled at world points (mm)."""

    def __init__(self, appearance: Appearance, cell: float = 0.5, size: int = 112) -> None:
        rng = np.random.default_rng(appearance.texture_seed)
        self.cell = cell
        self.appearance = appearance

        def band(sigma_mm: float) -> NDArray[np.float32]:
            f = ndimage.gaussian_filter(rng.normal(size=(size,) * 3), sigma_mm / cell,
                                        mode="wrap")
            return ((f - f.mean()) / f.std()).astype(np.float32)

        self._mottle = band(4.0)
        self._vessel_coarse = band(appearance.vessel_scale)
        self._vessel_fine = band(appearance.vessel_scale * 0.55)

    def _sample(self, field: NDArray[np.float32], points: FloatArray) -> FloatArray:
        coords = (points / self.cell).T
        return ndimage.map_coordinates(field, coords, order=1, mode="grid-wrap")

    def albedo(self, points: FloatArray, footprint: FloatArray | None = None) -> FloatArray:
        """(N, 3) linear RGB albedo at (N, 3) world points, mm.

        ``footprint`` (N,) is the size of a pixel on the surface, mm: vessels thinner
        than a pixel fade out instead of aliasing into speckle (a cheap mip-map)."""
        a = self.appearance
        mottle = 1.0 / (1.0 + np.exp(-1.5 * self._sample(self._mottle, points)))
        base = (np.outer(1 - mottle, a.mucosa) + np.outer(mottle, a.mucosa_dark))
        w = a.vessel_width
        v1 = np.exp(-(self._sample(self._vessel_coarse, points) / w) ** 2)
        v2 = 0.6 * np.exp(-(self._sample(self._vessel_fine, points) / (0.7 * w)) ** 2)
        vmask = np.clip(np.maximum(v1, v2), 0.0, 1.0)
        if footprint is not None:
            vmask = vmask * np.exp(-np.asarray(footprint) / 0.35)
        vmask = vmask[:, None]
        return base * (1 - vmask) + vmask * np.asarray(a.vessel)


@dataclass(frozen=True)
class RenderedFrame:
    """One rendered frame.

    Attributes:
        rgb: (H, W, 3) uint8, the frame as the scope shows it.
        depth: (H, W) float32, z-depth along the optical axis, mm (0 = no surface).
        radiance: (H, W, 3) float32, linear radiance before exposure and tone curve.
    """

    rgb: NDArray[np.uint8]
    depth: NDArray[np.float32]
    radiance: NDArray[np.float32]


class BronchoscopeRenderer:
    """Renders frames of one airway mesh through one camera."""

    def __init__(self, mesh: trimesh.Trimesh, intrinsics: Intrinsics,
                 appearance: Appearance | None = None, znear: float = 0.2,
                 zfar: float = 400.0, deformable: bool = False) -> None:
        """``deformable``: the mesh's vertices will move (:meth:`set_vertices`); its ray
        caster is then a :class:`~breathvl.airway.deformable_raycast.DeformableRayCaster`."""
        self.intrinsics = intrinsics
        self.appearance = appearance or Appearance()
        self.texture = SolidTexture(self.appearance)
        self._pyrender = pyrender = _import_pyrender()
        inside = mesh.copy()
        inside.invert()  # faces and normals now face into the lumen
        normals = np.asarray(inside.vertex_normals, dtype=np.float64)
        colors = np.ones((len(normals), 4), dtype=np.float32)
        colors[:, :3] = (normals + 1.0) / 2.0
        prim = pyrender.Primitive(positions=np.asarray(inside.vertices, dtype=np.float32),
                                  indices=np.asarray(inside.faces, dtype=np.uint32),
                                  color_0=colors, mode=pyrender.GLTF.TRIANGLES)
        self._scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0, 0, 0])
        self._mesh_node = self._scene.add(pyrender.Mesh([prim]))
        k = intrinsics
        cam = pyrender.IntrinsicsCamera(k.fx, k.fy, k.cx, k.cy, znear=znear, zfar=zfar)
        self._cam_node = self._scene.add(cam, pose=np.eye(4))
        self._renderer = _offscreen(pyrender, k.width, k.height)
        self._rays = intrinsics.pixel_rays().reshape(k.height, k.width, 3)
        self._raycaster: CastsRays
        self._deformable: DeformableRayCaster | None = None
        if deformable:
            self._inside_faces = np.ascontiguousarray(inside.faces, dtype=np.uint32)
            self._deformable = DeformableRayCaster(mesh.vertices, mesh.faces)
            self._raycaster = self._deformable
        else:
            self._raycaster = RayCaster(mesh)
        self._vignette = k.vignetting(self.appearance.vignetting)[..., None]
        self._distortion_map = self._build_distortion_map() if k.has_distortion else None
        self._rng = np.random.default_rng(self.appearance.texture_seed + 1)

    def _build_distortion_map(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        import cv2

        k = self.intrinsics
        # OpenCV (and cv2.remap) put pixel centres at integers: the corner-origin
        # principal point moves by half a pixel, and pixel (i, j) is the point (j, i)
        k_cv = k.K - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
        yy, xx = np.mgrid[0:k.height, 0:k.width].astype(np.float64)
        pts = np.stack([xx.ravel(), yy.ravel()], axis=1)[:, None, :]
        und = cv2.undistortPoints(pts, k_cv, np.asarray(k.distortion), P=k_cv)
        m = und.reshape(k.height, k.width, 2).astype(np.float32)
        return m[..., 0], m[..., 1]

    def set_vertices(self, vertices: FloatArray, normals: FloatArray | None = None) -> None:
        """Move the mesh's (V, 3) vertices, mm (same order as the mesh given; the renderer
        must be ``deformable``): rasterization, shading and ray casting all follow.

        ``normals``: (V, 3) unit vertex normals of the moved mesh, pointing out of the
        lumen as the mesh's own do; None = computed as trimesh computes them
        (:func:`inside_vertex_normals`, about as costly as a tenth of a frame), so a frame
        rendered after ``set_vertices(mesh.vertices)`` is the frame rendered before.
        """
        if self._deformable is None:
            raise RuntimeError("set_vertices needs BronchoscopeRenderer(..., deformable=True)")
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        pyrender = self._pyrender
        inside = (inside_vertex_normals(v, self._inside_faces) if normals is None
                  else -np.asarray(normals, dtype=np.float64).reshape(-1, 3))
        colors = np.ones((len(v), 4), dtype=np.float32)
        colors[:, :3] = (inside + 1.0) / 2.0
        prim = pyrender.Primitive(positions=v.astype(np.float32), indices=self._inside_faces,
                                  color_0=colors, mode=pyrender.GLTF.TRIANGLES)
        self._scene.remove_node(self._mesh_node)
        self._mesh_node = self._scene.add(pyrender.Mesh([prim]))
        self._deformable.move(v)

    def close(self) -> None:
        """Release the scene (the GL context is shared by the process, see _offscreen)."""
        self._scene.clear()
        if self._deformable is not None:
            self._deformable.close()

    def __enter__(self) -> BronchoscopeRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _rasterize(self, pose: Pose) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
        """World normals encoded as colours, and the GL depth (used only as a hit mask)."""
        self._scene.set_pose(self._cam_node, pose.matrix @ _GL_FROM_CV)
        color, depth = self._renderer.render(self._scene, flags=self._pyrender.RenderFlags.FLAT)
        return color, np.asarray(depth, dtype=np.float32)

    def render_depth(self, pose: Pose) -> NDArray[np.float32]:
        """(H, W) z-depth at ``pose`` through each pixel centre, mm (0 where nothing is
        hit); undistorted pinhole."""
        k = self.intrinsics
        return z_depth_image(self._raycaster, pose.position, pose.rotation,
                             self._rays.reshape(-1, 3), k.width, k.height)

    def radiance(self, pose: Pose) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Linear radiance (H, W, 3) and z-depth (H, W) at ``pose`` (pinhole, undistorted)."""
        color, raster_depth = self._rasterize(pose)
        depth = self.render_depth(pose)
        hit = (depth > 0) & (raster_depth > 0)
        n_cam = np.zeros(depth.shape + (3,), dtype=np.float64)
        n_world = color[hit].astype(np.float64) / 255.0 * 2.0 - 1.0
        n_world /= np.maximum(np.linalg.norm(n_world, axis=1, keepdims=True), 1e-9)
        n_cam[hit] = n_world @ pose.rotation  # world -> camera frame
        rays = self._rays
        z = depth[..., None].astype(np.float64)
        pts_cam = rays / rays[..., 2:3] * z  # (H, W, 3)
        dist = np.linalg.norm(pts_cam, axis=-1)
        ndotl = np.clip(-(n_cam * rays).sum(axis=-1), 0.0, 1.0)
        rad = np.zeros(depth.shape + (3,), dtype=np.float64)
        if hit.any():
            world = pose.camera_to_world(pts_cam[hit])
            footprint = dist[hit] / self.intrinsics.fx / np.maximum(ndotl[hit], 0.2)
            albedo = self.texture.albedo(world, footprint)
            a = self.appearance
            spec = a.specular * ndotl[hit] ** a.shininess
            rad[hit] = (albedo * ndotl[hit, None] + spec[:, None]) / np.maximum(
                dist[hit], 1.0)[:, None] ** 2
        return (rad * 100.0).astype(np.float32) * self._vignette, depth

    def expose(self, radiance: NDArray[np.float32], gain: float,
               noise: bool = True) -> NDArray[np.uint8]:
        """Tone-map linear radiance with the scope's ``gain`` to an 8-bit frame."""
        x = 1.0 - np.exp(-radiance * gain)  # filmic shoulder instead of hard clipping
        img = np.power(np.clip(x, 0.0, 1.0), 1.0 / 2.2)
        if noise and self.appearance.noise > 0:
            img = img + self._rng.normal(0.0, self.appearance.noise, img.shape)
        return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def render(self, pose: Pose, gain: float | None = None) -> RenderedFrame:
        """Render the frame at ``pose``; ``gain`` None = auto exposure for this frame."""
        rad, depth = self.radiance(pose)
        if gain is None:
            gain = auto_gain(rad)
        rgb = self.expose(rad, gain)
        if self._distortion_map is not None:
            import cv2

            mx, my = self._distortion_map
            rgb = np.asarray(cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderValue=(0, 0, 0)),
                             dtype=np.uint8)
            depth = np.asarray(cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderValue=0),
                               dtype=np.float32)
            rad = np.asarray(cv2.remap(rad, mx, my, cv2.INTER_LINEAR, borderValue=(0, 0, 0)),
                             dtype=np.float32)
        return RenderedFrame(rgb=rgb, depth=depth, radiance=rad)


def inside_vertex_normals(vertices: FloatArray, faces: NDArray[np.integer]) -> FloatArray:
    """(V, 3) unit vertex normals of a mesh, as trimesh computes them: face normals
    (right-handed in the faces' winding) summed at each vertex, weighted by the face's
    angle there; 0 at a vertex of no face.

    ``faces`` (F, 3) wound as the renderer's inverted mesh, so the normals point into
    the lumen."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]  # (F, 3, 3)
    e01, e02, e12 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], tri[:, 2] - tri[:, 1]
    fn = np.cross(e01, e02)
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)

    def unit(x: FloatArray) -> FloatArray:
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-300)

    u, w, x = unit(e01), unit(e02), unit(e12)
    angles = np.empty((len(f), 3))
    angles[:, 0] = np.arccos(np.clip((u * w).sum(axis=1), -1.0, 1.0))
    angles[:, 1] = np.arccos(np.clip((-u * x).sum(axis=1), -1.0, 1.0))
    angles[:, 2] = np.pi - angles[:, 0] - angles[:, 1]
    angles[(angles < 1e-8).any(axis=1)] = 0.0  # degenerate faces count for nothing
    rows = f.ravel()
    out = np.stack([np.bincount(rows, weights=(angles * fn[:, k:k + 1]).ravel(),
                                minlength=len(v)) for k in range(3)], axis=1)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)


def auto_gain(radiance: NDArray[np.float32], target: float = 1.6,
              percentile: float = 97.0) -> float:
    """The gain that puts the ``percentile`` of luminance at ``target`` before the
    tone curve (1 - exp(-1.6) = 80 % of full scale), as a scope's auto exposure does."""
    lum = radiance.mean(axis=-1)
    ref = float(np.percentile(lum, percentile))
    return target / max(ref, 1e-6)
