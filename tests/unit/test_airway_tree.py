"""CenterlineTree queries against hand-worked straight-segment geometry.

Tree: A (0,0,0)->(0,0,10), radius 2; B (0,0,10)->(10,0,10), radii 1 -> 2 linearly;
C (0,0,10)->(0,10,10), radius 1; D (child of B) (10,0,10)->(10,0,20), radius 1.
"""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.airway.tree import Branch, CenterlineTree
from breathvl.errors import UnknownBranch


@pytest.fixture
def tree() -> CenterlineTree:
    return CenterlineTree([
        Branch("A", None, ("B", "C"), 0, [[0, 0, 0], [0, 0, 5], [0, 0, 10]], [2, 2, 2]),
        Branch("B", "A", ("D",), 1, [[0, 0, 10], [10, 0, 10]], [1, 2]),
        Branch("C", "A", (), 1, [[0, 0, 10], [0, 10, 10]], [1, 1]),
        Branch("D", "B", (), 2, [[10, 0, 10], [10, 0, 20]], [1, 1]),
    ])


def test_nearest_branch_gives_name_and_perpendicular_distance(tree):
    names, dist = tree.nearest_branch([[3, 0, 5], [5, 1, 10], [2, 7, 10], [13, 0, 15]])
    assert names == ["A", "B", "C", "D"]
    np.testing.assert_allclose(dist, [3.0, 1.0, 2.0, 3.0])


def test_closest_on_branch_distance_tangent_arclength_and_radius(tree):
    c = tree.closest_on_branch([[5, 0, 13]], "B")
    np.testing.assert_allclose(c.distance, [3.0])
    np.testing.assert_allclose(c.point, [[5, 0, 10]])
    np.testing.assert_allclose(c.tangent, [[1, 0, 0]])
    np.testing.assert_allclose(c.arclength, [5.0])
    np.testing.assert_allclose(c.insertion_depth, [0.5])
    np.testing.assert_allclose(c.radius, [1.5])


def test_closest_on_branch_clamps_beyond_the_end(tree):
    # (0, 0, 14) is nearest to A's distal end (0, 0, 10), 4 mm away
    c = tree.closest_on_branch([[0, 0, 14]], "A")
    np.testing.assert_allclose(c.distance, [4.0])
    np.testing.assert_allclose(c.insertion_depth, [1.0])


def test_closest_on_branch_ignores_other_branches(tree):
    # the point lies on C but is asked about D: distance to D's nearest point (10,0,10)
    c = tree.closest_on_branch([[0, 5, 10]], "D")
    np.testing.assert_allclose(c.distance, [np.hypot(10, 5)])


def test_point_at_depth_and_locate_are_inverse(tree):
    p = np.array([0.0, 0.25, 0.3, 0.9])
    pts = tree.point_at_depth("A", p)
    np.testing.assert_allclose(pts, [[0, 0, 0], [0, 0, 2.5], [0, 0, 3], [0, 0, 9]])
    names, depth = tree.locate(pts + [0.1, 0.0, 0.0])
    assert names == ["A"] * 4
    np.testing.assert_allclose(depth, p, atol=1e-12)
    np.testing.assert_allclose(tree.point_at_depth("B", 0.5), [5, 0, 10])


def test_tangent_and_radius_at_depth(tree):
    np.testing.assert_allclose(tree.tangent_at_depth("C", 0.5), [0, 1, 0])
    np.testing.assert_allclose(tree.radius_at_depth("B", [0.0, 0.25, 1.0]), [1.0, 1.25, 2.0])


def test_topology_children_ancestors_descendants_path(tree):
    assert tree.root == "A"
    assert tree.children("A") == ("B", "C")
    assert tree.parent("D") == "B"
    assert tree.ancestors("D") == ["B", "A"]
    assert tree.ancestors("A") == []
    assert tree.descendants("A") == ["B", "D", "C"]
    assert tree.path_between("D", "C") == ["D", "B", "A", "C"]
    assert tree.path_between("A", "D") == ["A", "B", "D"]
    assert tree.path_between("C", "C") == ["C"]


def test_lengths_and_bounds(tree):
    np.testing.assert_allclose(tree.lengths, [10, 10, 10, 10])
    np.testing.assert_allclose(tree.bounds(), [[0, 0, 0], [10, 10, 20]])


def test_unknown_branch_names_the_branch(tree):
    with pytest.raises(UnknownBranch, match="'X'"):
        tree.point_at_depth("X", 0.5)
