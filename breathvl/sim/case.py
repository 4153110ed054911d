"""Generated cases: a map, a trajectory, the rendered video and its labels, on disk.

See :mod:`breathvl.io.case` for the folder layout. The same generator renders
through a phantom (by seed) or through any airway map given as mesh + centerline.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray

from breathvl import __version__
from breathvl.airway.io import load_map, save_map
from breathvl.airway.map import AirwayMap
from breathvl.errors import InvalidCase
from breathvl.geometry import Intrinsics
from breathvl.io.case import write_camera, write_jsonl
from breathvl.io.tum import write_tum
from breathvl.progress import progress_bar
from breathvl.sim.degradations import Degrader, plan_degradations
from breathvl.sim.divergence import (
    BodyWarp,
    check_divergence,
    describe_warp,
    make_warp,
    scope_statistics,
)
from breathvl.sim.labels import label_frame
from breathvl.sim.render import BronchoscopeRenderer, auto_gain
from breathvl.sim.scope_variation import apply_scope_look, check_scope, draw_scope_look, fov_mask
from breathvl.sim.trajectory import generate_trajectory

CASE_FORMAT_VERSION = 1
FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CaseSettings:
    """What to generate.

    Attributes:
        seed: seed of the phantom (when no map is given), trajectory and degradations.
        frames: number of frames, > 0.
        degradations: ``none``, ``default`` or ``heavy``.
        fps: frame rate, frames per second.
        width, height: image size, px.
        focal: fx = fy in px; None = 127 px scaled with the width (a 200x200 scope).
        write_depth: also write ``depth.npz`` (float16 z-depth in mm, one map per frame).
        scope: ``renderer`` (the frames as rendered) or ``varied`` (a scope look drawn
            from ``seed``, :mod:`breathvl.sim.scope_variation`, applied to every frame
            and written to ``case.json`` under ``scope_look``). Another value raises
            UnknownScope (a ValueError).
        divergence: ``none`` (the video is rendered through the map), ``static``,
            ``breathing`` or ``both``: rendered through a body that differs from the map
            by a warp drawn from ``seed`` (:mod:`breathvl.sim.divergence`); the map,
            poses and labels stay in the CT frame and the warp is written to
            ``case.json`` under ``divergence``. Another value raises UnknownDivergence
            (a ValueError).
    """

    seed: int = 0
    frames: int = 300
    degradations: str = "default"
    fps: float = 15.0
    width: int = 200
    height: int = 200
    focal: float | None = None
    write_depth: bool = False
    scope: str = "renderer"
    divergence: str = "none"

    def __post_init__(self) -> None:
        check_scope(self.scope)
        check_divergence(self.divergence)

    def intrinsics(self) -> Intrinsics:
        f = self.focal if self.focal is not None else 127.0 * self.width / 200.0
        return Intrinsics(fx=f, fy=f, cx=self.width / 2.0, cy=self.height / 2.0,
                          width=self.width, height=self.height)


def _settings_record(settings: CaseSettings) -> dict[str, object]:
    """``settings`` as written to case.json; the default scope and divergence are left
    out, so that a case rendered as before these settings existed is written as before."""
    d = asdict(settings)
    if d["scope"] == "renderer":
        del d["scope"]
    if d["divergence"] == "none":
        del d["divergence"]
    return d


def _map_for(settings: CaseSettings, mesh: Path | None, centerline: Path | None,
             progress: bool) -> AirwayMap:
    if mesh is None:
        from breathvl.sim.phantom import generate_phantom

        return generate_phantom(settings.seed, progress=progress)
    assert centerline is not None
    amap = load_map(mesh, centerline, validate=True)
    if any(b.landmark is None for b in amap.tree):
        from breathvl.airway.landmarks import compute_landmarks

        amap = AirwayMap(amap.mesh, compute_landmarks(amap), amap.meta)
    return amap


def _body(amap: AirwayMap, warp: BodyWarp
          ) -> tuple[trimesh.Trimesh, Callable[[float], tuple[FloatArray, FloatArray]] | None]:
    """The mesh to render through and, for a warp that changes over time, the function of
    t giving its vertices and normals (None: the mesh is warped once, or not at all)."""
    if warp.is_identity:
        return amap.mesh, None
    if warp.is_static:
        return trimesh.Trimesh(warp.displace(amap.mesh.vertices), amap.mesh.faces,
                               process=False), None
    return amap.mesh, warp.follow_surface(amap.mesh.vertices, amap.mesh.vertex_normals)


def generate_case(out: str | Path, settings: CaseSettings, mesh: Path | None = None,
                  centerline: Path | None = None, progress: bool = False) -> str:
    """Write a case folder and return a one-paragraph summary.

    Raises:
        InvalidCase: a non-positive frame count; InvalidAirwayMap for a bad map.
    """
    if settings.frames <= 0:
        raise InvalidCase(f"--frames must be positive, got {settings.frames}")
    if settings.fps <= 0:
        raise InvalidCase(f"--fps must be positive, got {settings.fps}")
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    amap = _map_for(settings, mesh, centerline, progress)
    t_map = time.perf_counter() - t0
    k = settings.intrinsics()
    plan = plan_degradations(settings.degradations, settings.frames, settings.fps, settings.seed)
    traj = generate_trajectory(amap, settings.frames, settings.fps, settings.seed,
                               contact_episodes=plan.of_kind("wall_contact"))
    degrader = Degrader(plan, k, settings.seed)
    look = draw_scope_look(settings.seed) if settings.scope == "varied" else None
    fov = fov_mask(look, k.height, k.width) if look is not None else None
    writer = cv2.VideoWriter(str(out / "video.mp4"), cv2.VideoWriter.fourcc(*"mp4v"),
                             settings.fps, (k.width, k.height))
    if not writer.isOpened():
        raise InvalidCase(f"cannot write {out / 'video.mp4'} (OpenCV has no mp4v encoder?)")
    labels = []
    depths = []
    gain = None
    warp = make_warp(settings.divergence, amap.tree, settings.seed)
    body_mesh, body_surface = _body(amap, warp)
    t1 = time.perf_counter()
    with BronchoscopeRenderer(body_mesh, k, deformable=body_surface is not None) as renderer:
        for f in progress_bar(range(settings.frames), desc="frames", unit="frame",
                              disable=not progress):
            t = float(traj.timestamps[f])
            if body_surface is not None:
                renderer.set_vertices(*body_surface(t))
            # the scope in the body: the planned CT pose carried through the warp
            body = warp.carry_pose(traj.poses[f], t)
            rad, depth = renderer.radiance(body)
            target = auto_gain(rad)
            # auto exposure follows the scene with a lag of a few frames
            gain = target if gain is None else float(np.exp(
                np.log(gain) + 0.35 * (np.log(target) - np.log(gain))))
            rgb = renderer.expose(rad, gain * degrader.exposure_factor(f))
            # blur follows the scope's motion relative to the tissue: the previous CT
            # pose carried through this frame's warp
            prev = warp.carry_pose(traj.poses[f - 1], t) if f > 0 else None
            rgb, deg = degrader.apply(f, rgb, depth, body, prev)
            if look is not None:
                rgb = apply_scope_look(rgb, depth, look, f)
            writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            # labels are of the CT: the map and the planned pose
            labels.append(label_frame(amap, traj.poses[f], k, t, f,
                                      has_gt=not deg.severe, degradations=deg.kinds, fov=fov))
            if settings.write_depth:
                depths.append(depth.astype(np.float16))
    writer.release()
    t_render = time.perf_counter() - t1
    save_map(out, amap)
    write_camera(out / "camera.json", k, settings.fps)
    write_tum(out / "poses_gt.tum", traj.timestamps, traj.poses)
    write_jsonl(out / "labels.jsonl", labels)
    if settings.write_depth:
        np.savez_compressed(out / "depth.npz", depth=np.stack(depths))
    n_gt = sum(lb.has_gt for lb in labels)
    counts: dict[str, int] = {}
    for lb in labels:
        for d in lb.degradations:
            counts[d] = counts.get(d, 0) + 1
    info = {
        "format_version": CASE_FORMAT_VERSION,
        "generator": f"breathvl {__version__}",
        "map": amap.meta,
        "settings": _settings_record(settings),
        "frames": settings.frames,
        "frames_with_gt": n_gt,
        "branches": len(amap.tree),
        "triangles": len(amap.mesh.faces),
        "targets": traj.targets,
        "degradation_frames": counts,
        "episodes": [asdict(e) for e in traj.episodes + plan.episodes],
        "timing_s": {"map": round(t_map, 2), "render": round(t_render, 2),
                     "total": round(time.perf_counter() - t0, 2)},
    }
    if look is not None:
        info["scope_look"] = asdict(look)
    if not warp.is_identity:
        info["divergence"] = {**describe_warp(warp, amap.tree),
                              "at_scope": scope_statistics(warp, traj.poses, traj.timestamps)}
    (out / "case.json").write_text(json.dumps(info, indent=2, default=str) + "\n")
    visited = list(dict.fromkeys(lb.branch for lb in labels if lb.branch))
    return (f"case -> {out}: {settings.frames} frames ({n_gt} with ground truth), "
            f"{len(amap.tree)} branches, visits {len(visited)} branches "
            f"({', '.join(visited[:8])}{', ...' if len(visited) > 8 else ''}); "
            f"map {t_map:.1f} s, frames {t_render:.1f} s "
            f"({1000 * t_render / settings.frames:.0f} ms/frame)")
