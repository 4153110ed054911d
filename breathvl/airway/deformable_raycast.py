"""Ray casting against a triangle mesh whose vertices move (same topology every time).

:class:`DeformableRayCaster` answers :meth:`RayCaster.cast` queries and takes new vertex
positions with :meth:`~DeformableRayCaster.move`. Rebuilding an embreex scene costs
about as much as rendering a frame (embreex copies the buffers element by element, a
120 k-triangle mesh takes 100-200 ms), so the ``refit`` backend calls the Embree 4
library that embreex ships directly (ctypes): the vertex buffer is shared with numpy,
and a move refits the BVH (``RTC_BUILD_QUALITY_REFIT`` on a dynamic scene, a few ms).
Rays go through ``rtcIntersect16`` in packets of 16. Where that library cannot be
loaded, the ``rebuild`` backend builds a new :class:`RayCaster` on every move.

Coordinates are shifted to the first vertices' bounding-box corner before they go to
Embree (single precision), as :class:`RayCaster` does; hits agree with it to float
precision (about 1e-5 mm).
"""

from __future__ import annotations

import ctypes
import glob
import os
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from breathvl.airway.raycast import RayCaster

FloatArray = NDArray[np.float64]
BACKENDS = ("refit", "rebuild")

# Embree 4 constants (rtcore_common.h, rtcore_buffer.h, rtcore_geometry.h, rtcore_scene.h)
_GEOMETRY_TYPE_TRIANGLE = 0
_BUFFER_TYPE_INDEX = 0
_BUFFER_TYPE_VERTEX = 1
_FORMAT_UINT3 = 0x5003
_FORMAT_FLOAT3 = 0x9003
_BUILD_QUALITY_LOW = 0
_BUILD_QUALITY_REFIT = 3
_SCENE_FLAG_DYNAMIC = 1
_INVALID_ID = 0xFFFFFFFF
# RTCRayHit16: 12 ray fields then the hit fields, 16 lanes of 4 bytes each. The packet
# is given 2 KiB (more than any Embree 4 build's RTCRayHit16, instance fields included).
_LANES = 16
_PACKET_FLOATS = 512
_TFAR, _MASK, _ID, _FLAGS = 8, 9, 10, 11
_PRIM_ID, _GEOM_ID = 12 + 5, 12 + 6

_LIB: Any = None
_LIB_ERROR: str | None = None


def _embree() -> Any:
    """The Embree 4 library embreex ships, with the signatures used here; None if absent."""
    global _LIB, _LIB_ERROR
    if _LIB is not None or _LIB_ERROR is not None:
        return _LIB
    try:
        import embreex

        here = os.path.dirname(embreex.__file__)
        found = sorted(glob.glob(os.path.join(here, os.pardir, "embreex.libs", "libembree4*.so*"))
                       + glob.glob(os.path.join(here, "libembree4*.so*")))
        lib = ctypes.CDLL(found[0] if found else "libembree4.so.4")
        vp, u32, i32, sz = ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_size_t
        sigs: dict[str, tuple[Any, list[Any]]] = {
            "rtcNewDevice": (vp, [ctypes.c_char_p]),
            "rtcReleaseDevice": (None, [vp]),
            "rtcGetDeviceError": (i32, [vp]),
            "rtcNewScene": (vp, [vp]),
            "rtcReleaseScene": (None, [vp]),
            "rtcSetSceneFlags": (None, [vp, i32]),
            "rtcSetSceneBuildQuality": (None, [vp, i32]),
            "rtcCommitScene": (None, [vp]),
            "rtcNewGeometry": (vp, [vp, i32]),
            "rtcReleaseGeometry": (None, [vp]),
            "rtcSetSharedGeometryBuffer": (None, [vp, i32, u32, i32, vp, sz, sz, sz]),
            "rtcSetGeometryBuildQuality": (None, [vp, i32]),
            "rtcUpdateGeometryBuffer": (None, [vp, i32, u32]),
            "rtcCommitGeometry": (None, [vp]),
            "rtcAttachGeometry": (u32, [vp, vp]),
            "rtcIntersect16": (None, [vp, vp, vp, vp]),
        }
        for name, (res, args) in sigs.items():
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = res, args
        _LIB = lib
    except (ImportError, OSError, AttributeError) as e:
        _LIB_ERROR = str(e)
    return _LIB


class DeformableRayCaster:
    """First-hit queries on a triangle mesh (mm) whose vertices :meth:`move`.

    Args:
        vertices: (V, 3) float64, mm.
        faces: (F, 3) int, vertex indices; fixed for the caster's life.
        backend: ``refit`` (Embree through ctypes, the default where it loads) or
            ``rebuild`` (a new embreex scene per move); None = the best available.
    """

    def __init__(self, vertices: FloatArray, faces: NDArray[np.integer],
                 backend: str | None = None) -> None:
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        self._faces = np.ascontiguousarray(np.asarray(faces).reshape(-1, 3), dtype=np.uint32)
        self._origin = v.min(axis=0)
        if backend is None:
            backend = "refit" if _embree() is not None else "rebuild"
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if backend == "refit" and _embree() is None:
            raise RuntimeError(f"cannot load Embree 4 for the refit backend: {_LIB_ERROR}")
        self.backend = backend
        self._device: Any = None
        self._scene: Any = None
        self._geometry: Any = None
        self._rebuilt: RayCaster | None = None
        if backend == "refit":
            self._open(v)
        else:
            self._rebuilt = RayCaster(trimesh.Trimesh(v, self._faces, process=False))

    def _open(self, v: FloatArray) -> None:
        lib = _embree()
        self._device = lib.rtcNewDevice(None)
        if not self._device:
            raise RuntimeError("rtcNewDevice failed")
        self._scene = lib.rtcNewScene(self._device)
        lib.rtcSetSceneFlags(self._scene, _SCENE_FLAG_DYNAMIC)
        lib.rtcSetSceneBuildQuality(self._scene, _BUILD_QUALITY_LOW)
        # float4 rows: Embree reads a vertex as 16 bytes, so the buffer needs no padding
        self._vertices = np.zeros((len(v), 4), dtype=np.float32)
        self._vertices[:, :3] = v - self._origin
        g = lib.rtcNewGeometry(self._device, _GEOMETRY_TYPE_TRIANGLE)
        lib.rtcSetSharedGeometryBuffer(g, _BUFFER_TYPE_VERTEX, 0, _FORMAT_FLOAT3,
                                       self._vertices.ctypes.data, 0, 16, len(v))
        lib.rtcSetSharedGeometryBuffer(g, _BUFFER_TYPE_INDEX, 0, _FORMAT_UINT3,
                                       self._faces.ctypes.data, 0, 12, len(self._faces))
        lib.rtcSetGeometryBuildQuality(g, _BUILD_QUALITY_REFIT)
        lib.rtcCommitGeometry(g)
        lib.rtcAttachGeometry(self._scene, g)
        self._geometry = g
        lib.rtcCommitScene(self._scene)
        self._check()

    def _check(self) -> None:
        err = _embree().rtcGetDeviceError(self._device)
        if err != 0:
            raise RuntimeError(f"Embree error {err}")

    def move(self, vertices: FloatArray) -> None:
        """New (V, 3) vertex positions, mm (same count and order as at construction)."""
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        if self.backend == "rebuild":
            self._rebuilt = RayCaster(trimesh.Trimesh(v, self._faces, process=False))
            return
        if len(v) != len(self._vertices):
            raise ValueError(f"{len(v)} vertices for a mesh of {len(self._vertices)}")
        lib = _embree()
        self._vertices[:, :3] = v - self._origin
        lib.rtcUpdateGeometryBuffer(self._geometry, _BUFFER_TYPE_VERTEX, 0)
        lib.rtcCommitGeometry(self._geometry)
        lib.rtcCommitScene(self._scene)
        self._check()

    def cast(self, origins: FloatArray, directions: FloatArray
             ) -> tuple[FloatArray, NDArray[np.int64]]:
        """As :meth:`RayCaster.cast`: (N,) distance along the unit direction, mm (inf where
        nothing is hit), and (N,) index of the face hit (-1 where none)."""
        if self._rebuilt is not None:
            return self._rebuilt.cast(origins, directions)
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if len(o) != len(d):
            raise ValueError(f"{len(o)} origins for {len(d)} directions")
        n = len(o)
        if n == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        packets = -(-n // _LANES)
        raw = np.zeros(packets * _PACKET_FLOATS + _LANES, dtype=np.float32)
        skip = (-raw.ctypes.data % 64) // 4  # packets are 64-byte aligned
        buf = raw[skip:skip + packets * _PACKET_FLOATS].reshape(packets, _PACKET_FLOATS)
        lanes = buf[:, :32 * _LANES].reshape(packets, 32, _LANES)
        ints = lanes.view(np.uint32)

        def put(field: int, values: FloatArray) -> None:
            col = np.zeros(packets * _LANES, dtype=np.float32)
            col[:n] = values
            lanes[:, field, :] = col.reshape(packets, _LANES)

        for k in range(3):
            put(k, o[:, k] - self._origin[k])  # org_x, org_y, org_z
            put(4 + k, d[:, k])  # dir_x, dir_y, dir_z
        lanes[:, _TFAR, :] = np.inf  # tnear (3) and time (7) stay 0
        ints[:, _MASK, :] = _INVALID_ID  # all mask bits
        ints[:, _PRIM_ID, :] = _INVALID_ID
        ints[:, _GEOM_ID, :] = _INVALID_ID
        valid = np.full(_LANES, -1, dtype=np.int32)
        tail = n - (packets - 1) * _LANES
        lib, scene, base, step = _embree(), self._scene, buf.ctypes.data, _PACKET_FLOATS * 4
        vp = valid.ctypes.data
        for i in range(packets - 1):
            lib.rtcIntersect16(vp, scene, base + i * step, None)
        valid[tail:] = 0
        lib.rtcIntersect16(vp, scene, base + (packets - 1) * step, None)
        tfar = lanes[:, _TFAR, :].reshape(-1)[:n].astype(np.float64)
        geom = ints[:, _GEOM_ID, :].reshape(-1)[:n]
        prim = ints[:, _PRIM_ID, :].reshape(-1)[:n].astype(np.int64)
        hit = geom != _INVALID_ID
        prim[~hit] = -1
        return np.where(hit, tfar, np.inf), prim

    def close(self) -> None:
        """Release the Embree scene and device (the caster cannot cast afterwards)."""
        lib = _LIB
        if lib is not None and self._scene:
            lib.rtcReleaseGeometry(self._geometry)
            lib.rtcReleaseScene(self._scene)
            lib.rtcReleaseDevice(self._device)
        self._scene = self._geometry = self._device = None

    def __del__(self) -> None:
        self.close()
