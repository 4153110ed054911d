"""Landmarks on the Y airway (geometry in tests/conftest.py)."""

from __future__ import annotations

import numpy as np

from breathvl.airway.landmarks import compute_landmarks, densify, viewpoint


def test_viewpoint_is_two_parent_radii_before_the_parent_end(small_tree):
    # trachea (0,0,40)->(0,0,0), radius 5: 10 mm before the carina
    np.testing.assert_allclose(viewpoint(small_tree, "RMB"), [0, 0, 10])
    np.testing.assert_allclose(viewpoint(small_tree, "Trachea"), [0, 0, 40])


def test_child_landmarks_lie_on_their_centerline_and_are_visible(small_map):
    tree = compute_landmarks(small_map)
    for name in ("RMB", "LMB"):
        lm = tree[name].landmark
        c = tree.closest_on_branch(lm[None], name)
        assert c.distance[0] < 1e-9
        view = viewpoint(tree, name)
        assert small_map.raycaster.visible(view, lm[None])[0]
        # farther than half the branch: the straight bronchus is seen deep in
        assert c.arclength[0] > 0.5 * tree[name].length
        # contiguity: the next 0.5 mm sample beyond it is hidden (or it is the end)
        pts, s = densify(tree[name])
        later = pts[s > c.arclength[0] + 1e-6]
        if len(later):
            assert not small_map.raycaster.visible(view, later[:1])[0]


def test_mirror_children_get_mirror_landmarks(small_map):
    tree = compute_landmarks(small_map)
    r, lft = tree["RMB"].landmark, tree["LMB"].landmark
    np.testing.assert_allclose(r * [-1, 1, 1], lft, atol=0.51)


def test_straight_root_sees_its_whole_centerline(small_map):
    tree = compute_landmarks(small_map)
    np.testing.assert_allclose(tree["Trachea"].landmark, [0, 0, 0], atol=1e-9)
