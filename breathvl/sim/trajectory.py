"""Bronchoscope trajectories a bronchoscopist would recognise.

The scope enters the trachea, inspects the right lung (upper, middle and lower lobe
segments, in that order: the depth-first order of the tree) and then the left,
returning through the carina. Between targets it follows the tree path, moving
fast in the trachea and main bronchi and slowly in segmental bronchi, with
pauses, back-and-forth jogs, sudden fast moves, rolls, glances at the wall and,
when asked, episodes pressed against the wall. The camera looks distally along
the branch it is in (as a scope does even while it is pulled back); its up
vector is parallel-transported so it never twists except by the roll the
operator applies.

Every position is checked against the mesh: the camera stays inside the lumen,
at least ``min_clearance`` mm from the wall (``contact_clearance`` during a
contact episode); offsets that would break that are shrunk toward the centerline.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from breathvl.airway.map import AirwayMap
from breathvl.airway.tree import CenterlineTree
from breathvl.geometry import Pose

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Episode:
    """A span of frames [start, end) during which something happens."""

    kind: str
    start: int
    end: int


@dataclass(frozen=True)
class TrajectorySettings:
    """Knobs of the trajectory generator (speeds in mm/s, angles in degrees).

    Attributes:
        enter_radius: a branch is entered only where its mean radius is at least this, mm.
        speed_fast, speed_medium, speed_slow: typical speeds in the trachea and main
            bronchi, in lobar, and in segmental and deeper bronchi.
        start_depth: insertion depth in the trachea of the first frame.
        max_offset: largest lateral offset from the centerline, fraction of the
            free radius (radius - min_clearance).
        wall_glance_deg: largest angle of a glance at the wall.
        min_clearance, contact_clearance: distance kept from the wall, mm.
    """

    enter_radius: float = 2.4
    speed_fast: float = 24.0
    speed_medium: float = 14.0
    speed_slow: float = 8.0
    start_depth: float = 0.2
    max_offset: float = 0.5
    wall_glance_deg: float = 45.0
    min_clearance: float = 1.0
    contact_clearance: float = 0.3
    pause_rate: float = 5.0  # per minute
    jog_rate: float = 6.0  # back-and-forth per minute
    jerk_rate: float = 4.0  # sudden fast moves per minute
    glance_rate: float = 8.0  # glances at the wall per minute


@dataclass
class Trajectory:
    """Camera poses at the frame times, and what the generator did.

    Attributes:
        timestamps: (F,) seconds.
        poses: F camera-to-world poses.
        route_branch: (F,) names of the branch of the route point followed.
        targets: the branches the route inspects, in order.
        episodes: pauses, jogs, jerks, glances and wall contacts, by frame.
    """

    timestamps: FloatArray
    poses: list[Pose]
    route_branch: list[str]
    targets: list[str]
    episodes: list[Episode] = field(default_factory=list)


def inspection_targets(tree: CenterlineTree, enter_radius: float) -> list[str]:
    """The deepest enterable branches, in depth-first (bronchoscopist's) order."""
    out: list[str] = []

    def enterable(name: str) -> bool:
        return tree[name].mean_radius >= enter_radius

    stack = [tree.root]
    while stack:
        name = stack.pop()
        kids = [c for c in tree.children(name) if enterable(c)]
        if not kids and name != tree.root:
            out.append(name)
        stack.extend(reversed(kids))
    return out


@dataclass
class _Route:
    branch: NDArray[np.int64]   # (R,) branch index of each route sample
    depth: FloatArray           # (R,) insertion depth on that branch
    points: FloatArray          # (R, 3)
    tangent: FloatArray         # (R, 3) distal tangent
    radius: FloatArray          # (R,)
    target_at: list[int]        # route index where each target is reached


def _walk(tree: CenterlineTree, a: tuple[str, float], b: tuple[str, float], step: float
          ) -> list[tuple[int, float]]:
    """(branch index, depth) samples every ``step`` mm along the tree from a to b."""
    path = tree.path_between(a[0], b[0])
    samples: list[tuple[str, float, float]] = []  # (branch, p from, p to)
    if len(path) == 1:
        samples.append((a[0], a[1], b[1]))
    else:
        # path = [a, ..., common ancestor, ..., b]: climb to the common ancestor, then descend
        i = 0
        cur, p = a
        while i + 1 < len(path) and path[i + 1] == tree.parent(path[i]):
            samples.append((cur, p, 0.0))
            cur, p = path[i + 1], 1.0
            i += 1
        while i + 1 < len(path):
            samples.append((cur, p, 1.0))
            cur, p = path[i + 1], 0.0
            i += 1
        samples.append((cur, p, b[1]))
    out: list[tuple[int, float]] = []
    for name, p0, p1 in samples:
        length = tree[name].length
        n = max(1, int(abs(p1 - p0) * length / step))
        idx = tree.index(name)
        out.extend((idx, float(p)) for p in np.linspace(p0, p1, n + 1)[:-1])
    out.append((tree.index(b[0]), float(b[1])))
    return out


def _build_route(tree: CenterlineTree, waypoints: list[tuple[str, float]], step: float) -> _Route:
    samples: list[tuple[int, float]] = []
    target_at = []
    for a, b in zip(waypoints[:-1], waypoints[1:], strict=True):
        leg = _walk(tree, a, b, step)
        samples.extend(leg[:-1])
        target_at.append(len(samples))
    samples.append((tree.index(waypoints[-1][0]), waypoints[-1][1]))
    bi = np.array([s[0] for s in samples], dtype=np.int64)
    dp = np.array([s[1] for s in samples])
    pts = np.empty((len(samples), 3))
    tan = np.empty((len(samples), 3))
    rad = np.empty(len(samples))
    for idx in np.unique(bi):
        m = bi == idx
        name = tree.names[idx]
        pts[m] = tree.point_at_depth(name, dp[m])
        tan[m] = tree.tangent_at_depth(name, dp[m])
        rad[m] = tree.radius_at_depth(name, dp[m])
    return _Route(bi, dp, pts, tan, rad, target_at)


def _smooth_noise(rng: np.random.Generator, n: int, sigma_frames: float) -> FloatArray:
    x = gaussian_filter1d(rng.normal(size=n + 1), sigma_frames, mode="nearest")
    return x / max(float(np.std(x)), 1e-9)


def draw_episodes(rng: np.random.Generator, n: int, fps: float, per_minute: float,
              dur_s: tuple[float, float], kind: str) -> list[Episode]:
    """Poisson-many episodes of ``kind`` (``per_minute`` of video), each lasting a uniform
    draw from ``dur_s`` seconds, clipped to the ``n`` frames."""
    out = []
    expected = per_minute * n / fps / 60.0
    for _ in range(rng.poisson(expected)):
        start = int(rng.integers(0, max(n - 1, 1)))
        length = max(1, int(rng.uniform(*dur_s) * fps))
        out.append(Episode(kind, start, min(n, start + length)))
    return out


def active_episode(episodes: list[Episode], frame: int) -> Episode | None:
    """The first episode spanning ``frame``, or None."""
    return next((e for e in episodes if e.start <= frame < e.end), None)


def _clearance(amap: AirwayMap, points: FloatArray) -> FloatArray:
    """(N,) approximate distance to the wall: the shortest of 26 rays per point, mm."""
    g = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1)
                  if (x, y, z) != (0, 0, 0)], dtype=np.float64)
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    o = np.repeat(points, len(g), axis=0)
    d = np.tile(g, (len(points), 1))
    dist, _ = amap.raycaster.cast(o, d)
    return dist.reshape(len(points), len(g)).min(axis=1)


def generate_trajectory(amap: AirwayMap, frames: int, fps: float, seed: int,
                        contact_episodes: list[Episode] | None = None,
                        settings: TrajectorySettings | None = None,
                        up_hint: FloatArray | None = None) -> Trajectory:
    """A trajectory of ``frames`` poses at ``fps`` through ``amap``.

    Args:
        contact_episodes: frame spans during which the scope is pressed to the wall.
        up_hint: world direction shown as image-up at the start (default: anterior,
            +y for RAS maps and -y for LPS maps).
    """
    cfg = settings or TrajectorySettings()
    rng = np.random.default_rng(seed)
    tree = amap.tree
    dt = 1.0 / fps
    targets = inspection_targets(tree, cfg.enter_radius)
    if not targets:
        targets = [c for c in tree.children(tree.root)] or [tree.root]

    # -- the route: start in the trachea, then targets in DFS order (right lung, then left),
    # back to the trachea. When the tour does not fit the frames, keep the longest prefix of
    # a round-robin over lobes (first target of every lobe, then second, ...), re-sorted
    # into DFS order, so a short case still sweeps the lobes in the order a scope would.
    depths = {t: float(rng.uniform(0.35, 0.8)) for t in targets}
    lobe_names = ("RUL", "RML", "RLL", "LUL", "LLL")

    def lobe_of(t: str) -> str:
        up = [t, *tree.ancestors(t)]
        named = [a for a in up if a in lobe_names]
        return named[0] if named else next((a for a in up if tree[a].generation == 2), t)

    by_lobe: dict[str, list[str]] = {}
    for t in targets:
        by_lobe.setdefault(lobe_of(t), []).append(t)
    priority = [lst[k] for k in range(max(map(len, by_lobe.values()), default=0))
                for lst in by_lobe.values() if k < len(lst)]
    order = {t: i for i, t in enumerate(targets)}

    def plan(chosen: list[str]) -> tuple[_Route, FloatArray, float]:
        wps: list[tuple[str, float]] = [(tree.root, cfg.start_depth)]
        wps += [(t, depths[t]) for t in sorted(chosen, key=order.__getitem__)]
        wps.append((tree.root, 0.6))
        r = _build_route(tree, wps, step=0.25)
        sp = np.where(r.radius >= 5.5, cfg.speed_fast,
                      np.where(r.radius >= 3.5, cfg.speed_medium, cfg.speed_slow))
        return r, sp, float(np.sum(0.25 / sp)) * 1.35 + 1.0 * len(chosen)

    n_keep = len(priority)
    route, speed, estimate = plan(priority)
    while n_keep > 1 and estimate > frames * dt:
        n_keep -= 1
        route, speed, estimate = plan(priority[:n_keep])
    targets = sorted(priority[:n_keep], key=order.__getitem__)
    radius_class = speed

    # -- episodes of the operator's hand
    pauses = draw_episodes(rng, frames, fps, cfg.pause_rate, (0.4, 1.5), "pause")
    jogs = draw_episodes(rng, frames, fps, cfg.jog_rate, (0.6, 1.6), "jog")
    jerks = draw_episodes(rng, frames, fps, cfg.jerk_rate, (0.15, 0.4), "jerk")
    glances = draw_episodes(rng, frames, fps, cfg.glance_rate, (0.8, 2.0), "glance")
    contacts = list(contact_episodes or [])

    # -- arclength along the route over time
    s = np.zeros(frames)
    route_len = (len(route.points) - 1) * 0.25
    pos = 0.0
    speed_jitter = np.exp(0.25 * _smooth_noise(rng, frames, 0.7 * fps))
    dwell_left = 0.0
    next_target = 1
    v_smooth = 0.0
    for f in range(frames):
        i = min(int(pos / 0.25), len(route.points) - 1)
        v = float(radius_class[i]) * speed_jitter[f]
        if dwell_left > 0:
            dwell_left -= dt
            v = 0.0
        elif next_target < len(route.target_at) and i >= route.target_at[next_target - 1]:
            dwell_left = float(rng.uniform(0.5, 1.5))  # look around at the target
            next_target += 1
        if active_episode(pauses, f) or active_episode(contacts, f):
            v = 0.0
        jog = active_episode(jogs, f)
        if jog is not None:
            v = -v if (f - jog.start) < (jog.end - jog.start) / 2 else v
        if active_episode(jerks, f):
            v = 3.0 * abs(v) + 10.0
        v_smooth += (v - v_smooth) * min(1.0, dt / 0.12)  # the hand has inertia
        pos = float(np.clip(pos + v_smooth * dt, 0.0, route_len))
        s[f] = pos
    ri = np.minimum((s / 0.25).astype(int), len(route.points) - 1)
    frac = np.clip(s / 0.25 - ri, 0.0, 1.0)
    rj = np.minimum(ri + 1, len(route.points) - 1)
    center = route.points[ri] * (1 - frac[:, None]) + route.points[rj] * frac[:, None]
    radius = route.radius[ri]

    # -- view direction: distal tangent, low-passed like a scope tip that bends smoothly
    tangent = route.tangent[ri].copy()
    alpha = min(1.0, dt / 0.25)
    fwd = np.empty_like(tangent)
    fwd[0] = tangent[0]
    for f in range(1, frames):
        v = fwd[f - 1] + alpha * (tangent[f] - fwd[f - 1])
        fwd[f] = v / np.linalg.norm(v)

    # -- parallel-transported up vector and the operator's roll
    if up_hint is None:
        up_hint = np.array([0.0, -1.0, 0.0]) if tree.orientation == "LPS" else np.array(
            [0.0, 1.0, 0.0])
    up = np.empty_like(fwd)
    u0 = up_hint - np.dot(up_hint, fwd[0]) * fwd[0]
    if np.linalg.norm(u0) < 1e-6:
        u0 = np.cross(fwd[0], [1.0, 0.0, 0.0])
    up[0] = u0 / np.linalg.norm(u0)
    for f in range(1, frames):
        u = up[f - 1] - np.dot(up[f - 1], fwd[f]) * fwd[f]
        up[f] = u / np.linalg.norm(u)
    roll = np.deg2rad(35.0) * _smooth_noise(rng, frames, 1.5 * fps)[:frames]

    # -- lateral offset and glances at the wall
    side = np.cross(fwd, up)
    theta = np.cumsum(rng.normal(0.0, 0.08, frames))
    rho = cfg.max_offset * 0.5 * (1 + np.tanh(0.8 * _smooth_noise(rng, frames, fps)[:frames]))
    glance = np.zeros(frames)
    glance_dir = np.zeros(frames)
    for e in glances + contacts:
        n = e.end - e.start
        peak = np.deg2rad(cfg.wall_glance_deg * rng.uniform(0.5, 1.0)) if e.kind == "glance" \
            else np.deg2rad(rng.uniform(45.0, 70.0))
        shape = np.sin(np.linspace(0, np.pi, n)) if e.kind == "glance" else np.minimum(
            1.0, np.sin(np.linspace(0, np.pi, n)) * 2.5)
        glance[e.start:e.end] = np.maximum(glance[e.start:e.end], peak * shape)
        glance_dir[e.start:e.end] = rng.uniform(0, 2 * np.pi)
    contact_mask = np.zeros(frames, dtype=bool)
    for e in contacts:
        contact_mask[e.start:e.end] = True

    offdir = np.cos(theta)[:, None] * side + np.sin(theta)[:, None] * up
    gdir = np.cos(glance_dir)[:, None] * side + np.sin(glance_dir)[:, None] * up
    # during contact the offset goes toward the wall the scope looks at
    offdir = np.where(contact_mask[:, None], gdir, offdir)
    free = np.maximum(radius - cfg.min_clearance, 0.0)
    mag = np.where(contact_mask, np.maximum(radius - cfg.contact_clearance, 0.0), rho * free)
    positions = center + offdir * mag[:, None]
    need = np.where(contact_mask, cfg.contact_clearance, cfg.min_clearance)
    # shrink offsets that come too close to the wall (junctions, bends, real meshes)
    for _ in range(12):
        clear = _clearance(amap, positions)
        inside = amap.contains(positions)
        bad = (clear < need) | ~inside
        if not bad.any():
            break
        mag[bad] *= 0.7
        positions[bad] = center[bad] + offdir[bad] * mag[bad, None]
    else:
        positions[bad] = center[bad]

    poses = []
    for f in range(frames):
        look = fwd[f]
        if glance[f] > 0:
            axis = np.cross(fwd[f], gdir[f])
            look = Rotation.from_rotvec(axis / np.linalg.norm(axis) * glance[f]).apply(fwd[f])
        poses.append(Pose.look_at(positions[f], look, up[f], roll=float(roll[f])))

    episodes = sorted(pauses + jogs + jerks + glances + contacts, key=lambda e: e.start)
    return Trajectory(timestamps=np.arange(frames) / fps, poses=poses,
                      route_branch=[tree.names[i] for i in route.branch[ri]],
                      targets=targets, episodes=episodes)
