"""The atlas backend on a generated phantom: frames rendered at known poses.

One phantom (seed 11) and its atlas are built once for the module (slow tests);
frames are rendered by the simulator's bronchoscope renderer at poses on chosen
branches, and every assertion compares with the ground truth of those poses, computed
the way the case labels are (nearest centerline; visible landmark points), never with
values of a previous run. The fast tests use the small Y airway of conftest.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

from breathvl.airway.map import AirwayMap
from breathvl.errors import BadFrame
from breathvl.geometry import Intrinsics, Pose
from breathvl.semantic.atlas import AtlasBackend
from breathvl.semantic.backend import make_backend
from breathvl.semantic.consistency import check_consistency
from breathvl.semantic.context import MotionContext
from breathvl.sim.labels import label_frame

SEED = 11
# (branch, insertion depth, roll in degrees) of the test frames: every generation
# from the trachea to a segment, both lungs, several rolls
VIEWS = [("Trachea", 0.35, 0.0), ("Trachea", 0.8, 40.0), ("RMB", 0.5, -30.0),
         ("LMB", 0.5, 75.0), ("RIB", 0.5, 10.0), ("LLL", 0.4, -60.0), ("RLL", 0.5, 120.0),
         ("LUL", 0.5, 20.0)]


@dataclass(frozen=True)
class View:
    branch: str
    insertion_depth: float
    pose: Pose
    frame: NDArray[np.uint8]
    landmarks: dict[str, tuple[float, float]]


@pytest.fixture(scope="module")
def phantom() -> AirwayMap:
    from breathvl.sim.phantom import generate_phantom

    return generate_phantom(SEED)


@pytest.fixture(scope="module")
def intrinsics() -> Intrinsics:
    return Intrinsics.default_bronchoscope()


@pytest.fixture(scope="module")
def views(phantom: AirwayMap, intrinsics: Intrinsics) -> list[View]:
    from breathvl.sim.render import BronchoscopeRenderer

    tree = phantom.tree
    out = []
    with BronchoscopeRenderer(phantom.mesh, intrinsics) as renderer:
        for name, p, roll in VIEWS:
            position = tree.point_at_depth(name, p)
            forward = tree.tangent_at_depth(name, p)
            pose = Pose.look_at(position, forward, np.array([0.0, 0.0, 1.0]),
                                roll=np.deg2rad(roll))
            label = label_frame(phantom, pose, intrinsics, 0.0, 0, True, [])
            assert label.branch == name  # the pose is labelled as meant
            out.append(View(name, float(label.insertion_depth or 0.0), pose,
                            renderer.render(pose).rgb,
                            {lm.name: (lm.x, lm.y) for lm in label.landmarks}))
    return out


@pytest.fixture(scope="module")
def backend(phantom: AirwayMap, intrinsics: Intrinsics) -> AtlasBackend:
    """The registry's atlas with its default, shading-based depth estimator."""
    b = make_backend("atlas", phantom, intrinsics)
    assert isinstance(b, AtlasBackend)
    return b


def context_of(phantom: AirwayMap, branch: str) -> MotionContext:
    """What a correctly tracked scope's history is inside ``branch``: the last three
    branches of the path from the trachea."""
    path = [*reversed(phantom.tree.ancestors(branch)), branch]
    return MotionContext(tuple(path[-3:]))


@pytest.mark.slow
def test_atlas_with_context_proposes_the_branch_and_depth_of_every_frame(
        backend: AtlasBackend, views: list[View], phantom: AirwayMap) -> None:
    for i, v in enumerate(views):
        ctx = context_of(phantom, v.branch)
        prop = backend.propose(v.frame, i, ctx)
        assert prop.rejected is None
        assert prop.branch == v.branch, (v.branch, v.insertion_depth, prop.description)
        assert abs(prop.insertion_depth - v.insertion_depth) < 0.2, prop
        assert check_consistency(prop, ctx, phantom.tree).valid
        assert prop.frame == i and prop.backend == "atlas" and prop.latency_ms > 0


@pytest.mark.slow
def test_atlas_without_context_gets_most_frames_right(
        backend: AtlasBackend, views: list[View]) -> None:
    right = sum(backend.propose(v.frame, i, None).branch == v.branch
                for i, v in enumerate(views))
    assert right >= len(views) // 2 + 1


@pytest.mark.slow
def test_atlas_landmarks_are_where_the_ground_truth_sees_them(
        backend: AtlasBackend, views: list[View], phantom: AirwayMap,
        intrinsics: Intrinsics) -> None:
    """The best entry's roll must be recovered for landmarks to land in place."""
    hits = total = 0
    for i, v in enumerate(views):
        prop = backend.propose(v.frame, i, context_of(phantom, v.branch))
        found = {lm.name: (lm.x, lm.y) for lm in prop.landmarks}
        for name, (x, y) in v.landmarks.items():
            total += 1
            if name in found and np.hypot(found[name][0] - x, found[name][1] - y) \
                    <= 0.15 * intrinsics.width:
                hits += 1
    assert total >= 5
    assert hits >= 0.7 * total


@pytest.mark.slow
def test_best_atlas_entry_recovers_the_roll_of_a_rolled_view(
        phantom: AirwayMap, intrinsics: Intrinsics, backend: AtlasBackend) -> None:
    """A view rendered at an atlas entry's pose rolled by a known angle is matched to
    that entry with that roll (the sign convention of ``entry_pose``)."""
    entry = backend.size // 3
    for steps in (3, -5):
        target = backend.entry_pose(entry, steps)
        samples = backend._render(target.rotation[None], target.position[None])
        # _render returns descriptors; the log is undone so match() sees depth
        m = backend.match(np.exp(samples[0]), None)
        best = int(np.argmax(m.likelihood))
        got = backend.entry_pose(best, int(m.roll_index[best]))
        assert np.linalg.norm(got.position - target.position) < 1e-9
        np.testing.assert_allclose(got.rotation, target.rotation, atol=1e-9)


@pytest.mark.slow
def test_atlas_rejects_a_blank_frame_and_refuses_a_wrong_size(
        backend: AtlasBackend) -> None:
    for level in (0, 128, 255):
        blank = np.full((200, 200, 3), level, dtype=np.uint8)
        prop = backend.propose(blank, 3, None)
        assert prop.rejected == "flat_frame"
        assert prop.branch is None and prop.confidence == 0.0
    with pytest.raises(BadFrame):
        backend.propose(np.zeros((100, 120, 3), dtype=np.uint8), 4, None)


class SetDepth:
    """A depth 'estimator' that returns whatever ``depth`` is set to (the frame is
    ignored)."""

    name = "set"

    def __init__(self, depth: NDArray[np.float32]) -> None:
        self.depth = depth

    def estimate(self, frame: NDArray[np.uint8]) -> NDArray[np.float32]:
        return self.depth


class AnalyticDepth:
    """A depth 'estimator' whose map, in the *distorted* frame, is a known function
    of the undistorted ray through each pixel: g(x, y) = 2 + x + 3 y² (x, y the
    normalized pinhole coordinates), found with OpenCV's own undistortPoints."""

    name = "analytic"

    def __init__(self, k: Intrinsics) -> None:
        import cv2

        k_cv = k.K - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])  # centres at integers
        yy, xx = np.mgrid[0:k.height, 0:k.width].astype(np.float64)
        pts = np.stack([xx.ravel(), yy.ravel()], axis=1)[:, None, :]
        und = cv2.undistortPoints(pts, k_cv, np.asarray(k.distortion)).reshape(-1, 2)
        self.map = self.g(und[:, 0], und[:, 1]).reshape(k.height, k.width).astype(np.float32)

    @staticmethod
    def g(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        return 2.0 + x + 3.0 * y * y

    def estimate(self, frame: NDArray[np.uint8]) -> NDArray[np.float32]:
        return self.map


def test_frame_samples_undistort_a_distorted_depth_map(small_map: AirwayMap) -> None:
    from breathvl.semantic.atlas import AtlasSettings

    k = Intrinsics(fx=127.0, fy=127.0, cx=100.0, cy=100.0, width=200, height=200,
                   distortion=(-0.25, 0.05, 0.0, 0.0, 0.0))
    est = AnalyticDepth(k)
    settings = AtlasSettings(frame_blur_px=0.0, spacing=10.0, lateral=(), tilt_azimuths=0)
    frame = np.zeros((200, 200, 3), np.uint8)
    atlas = AtlasBackend(small_map, k, depth_estimator=est, settings=settings)
    rays = atlas._rays
    expected = est.g(rays[:, 0] / rays[:, 2], rays[:, 1] / rays[:, 2])
    got = atlas.frame_samples(frame)
    np.testing.assert_allclose(got, expected, rtol=0.01)
    # read on the pinhole grid instead, the same map is visibly wrong at the rim
    plain = AtlasBackend(small_map, k, depth_estimator=est, settings=settings,
                         undistort_depth=False).frame_samples(frame)
    assert np.max(np.abs(plain - expected) / expected) > 0.05


def test_atlas_on_the_y_airway_needs_the_context_to_tell_left_from_right(
        small_map: AirwayMap) -> None:
    """The Y airway is mirror-symmetric: from inside, the two bronchi look alike up to
    a roll. Depth rendered in a bronchus (an estimator returning the true z-depth)
    is therefore split evenly between them without context, and given to the right
    one by the context; trachea frames go to the trachea. Insertion depths match."""
    from breathvl.registration.depth_render import DepthRenderer

    k = Intrinsics.default_bronchoscope()
    renderer = DepthRenderer(small_map, k, width=200)

    est = SetDepth(np.ones((200, 200), np.float32))  # set to the true depth per frame
    atlas = AtlasBackend(small_map, k, depth_estimator=est)
    tree = small_map.tree
    # any frame that is not flat: the estimator ignores it
    frame = np.repeat(np.linspace(0, 255, 200, dtype=np.uint8)[None, :, None], 200, axis=0)
    frame = np.repeat(frame, 3, axis=2)
    for name, p, roll in (("RMB", 0.5, 0.3), ("LMB", 0.45, -1.0), ("Trachea", 0.4, 2.0),
                          ("Trachea", 0.7, -0.5)):
        pose = Pose.look_at(tree.point_at_depth(name, p), tree.tangent_at_depth(name, p),
                            np.array([0.0, 1.0, 0.0]), roll=roll)
        est.depth = renderer.render_poses([pose])[0]
        truth, depth = tree.locate(pose.position[None])
        assert truth[0] == name
        ctx = MotionContext(("Trachea", name) if name != "Trachea" else ("Trachea",))
        prop = atlas.propose(frame, 0, ctx)
        assert prop.branch == name
        assert abs(prop.insertion_depth - depth[0]) < 0.1
        alone = atlas.propose(frame, 0, None)
        if name == "Trachea":
            assert alone.branch == "Trachea"
        else:
            post = atlas.match(atlas.frame_samples(frame), None).posterior
            right, left = post[tree.index("RMB")], post[tree.index("LMB")]
            assert right + left > 0.75
            assert abs(right - left) < 0.2 * (right + left)


def test_a_field_of_view_keeps_the_atlas_samples_inside_it(small_map: AirwayMap) -> None:
    """With a real scope's circular field of view (radius 60 px about the principal
    point of a 200 px camera), the polar grid stays inside it: a depth map that
    differs only outside the circle gives the same frame samples."""
    from breathvl.io.optics import FieldOfView, ScopeOptics
    from breathvl.semantic.atlas import AtlasSettings
    from breathvl.tracking.methods import scope_backend_options

    k = Intrinsics.default_bronchoscope()
    optics = ScopeOptics(fov=FieldOfView("circle", circle=(k.cx, k.cy, 60.0)))
    base = AtlasSettings(frame_blur_px=0.0, spacing=10.0, lateral=(), tilt_azimuths=0)
    opts = scope_backend_options("atlas", {"settings": base}, optics, k, k)
    assert opts["settings"].max_radius_px == pytest.approx(60.0, abs=1.0)
    assert "depth_estimator" not in opts  # no vignetting calibrated: the atlas's own

    est = SetDepth(np.ones((200, 200), np.float32))
    atlas = AtlasBackend(small_map, k, depth_estimator=est, settings=opts["settings"])
    whole = AtlasBackend(small_map, k, depth_estimator=est, settings=base)
    frame = np.zeros((200, 200, 3), np.uint8)
    yy, xx = np.mgrid[0:200, 0:200]
    outside = np.hypot(xx + 0.5 - k.cx, yy + 0.5 - k.cy) > 60.0
    first = atlas.frame_samples(frame).copy()
    first_whole = whole.frame_samples(frame).copy()
    est.depth = np.where(outside, 50.0, 1.0).astype(np.float32)
    np.testing.assert_array_equal(atlas.frame_samples(frame), first)
    assert not np.array_equal(whole.frame_samples(frame), first_whole)  # it looked there
    r = np.hypot(atlas._rays[:, 0] / atlas._rays[:, 2] * k.fx,
                 atlas._rays[:, 1] / atlas._rays[:, 2] * k.fy)
    assert r.max() < 60.0


def test_scope_options_scale_to_the_working_camera_and_bring_the_vignetting() -> None:
    from breathvl.errors import BreathVLError
    from breathvl.io.optics import FieldOfView, ScopeOptics, Vignetting
    from breathvl.perception.depth import ShadingDepthEstimator
    from breathvl.perception.working import working_intrinsics
    from breathvl.tracking.methods import scope_backend_options

    k = Intrinsics(fx=400.0, fy=400.0, cx=320.0, cy=240.0, width=640, height=480)
    working = working_intrinsics(k, 2)
    vig = Vignetting(centre=(320.0, 240.0), radii=(0.0, 200.0, 400.0), gain=(1.0, 0.8, 0.5),
                     frames=10)
    optics = ScopeOptics(fov=FieldOfView("circle", circle=(320.0, 240.0, 230.0)),
                         vignetting=vig)
    opts = scope_backend_options("atlas", {}, optics, k, working)
    assert opts["settings"].max_radius_px == pytest.approx(115.0, abs=1.0)
    assert isinstance(opts["depth_estimator"], ShadingDepthEstimator)
    assert scope_backend_options("openai", {"model": "m"}, optics, k, working) == {"model": "m"}
    full = scope_backend_options("atlas", {}, ScopeOptics(fov=FieldOfView()), k, working)
    assert full == {}  # nothing to restrict: the cached atlas is the same
    off = ScopeOptics(fov=FieldOfView("circle", circle=(60.0, 60.0, 40.0)))
    with pytest.raises(BreathVLError, match="principal point"):
        scope_backend_options("atlas", {}, off, k, working)
