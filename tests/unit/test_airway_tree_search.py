"""CenterlineTree.closest on trees of many segments, where it searches only the
segments near the points: the answer must be bit for bit that of a search over every
segment, written as the implementation before that change (numpy's einsums)."""

from __future__ import annotations

import numpy as np
import pytest

from breathvl.airway.tree import _PREFILTER_SEGMENTS, Branch, CenterlineTree


def _wiggly_tree(rng: np.random.Generator, steps: int = 300) -> CenterlineTree:
    """A root and two generations of children, each a random walk of ``steps`` steps
    of 1-2.5 mm (the root's 400)."""
    def walk(start, direction, n):
        steps = direction + 0.4 * rng.normal(size=(n, 3))
        steps *= rng.uniform(1.0, 2.5, size=(n, 1)) / np.linalg.norm(steps, axis=1, keepdims=True)
        return np.vstack([start, start + np.cumsum(steps, axis=0)])

    pts = {"T": walk(np.array([10.0, -40.0, 300.0]), np.array([0.0, 0.0, -1.0]), 400)}
    tree = {"T": (None, ("L", "R"), 0), "L": ("T", ("L1", "L2"), 1), "R": ("T", ("R1", "R2"), 1),
            "L1": ("L", (), 2), "L2": ("L", (), 2), "R1": ("R", (), 2), "R2": ("R", (), 2)}
    heading = {"L": [-1, 0, -1], "R": [1, 0, -1], "L1": [-1, 1, -1], "L2": [-1, -1, -1],
               "R1": [1, 1, -1], "R2": [1, -1, -1]}
    for name in ("L", "R", "L1", "L2", "R1", "R2"):
        parent = tree[name][0]
        pts[name] = walk(pts[parent][-1], np.asarray(heading[name], float), steps)
    return CenterlineTree([Branch(n, p, c, g, pts[n], np.full(len(pts[n]), 3.0))
                           for n, (p, c, g) in tree.items()])


def _closest_everywhere(tree: CenterlineTree, q: np.ndarray) -> tuple[np.ndarray, ...]:
    """The search over every segment, as CenterlineTree._closest was written before."""
    a, u, ln = tree._seg_a, tree._seg_dir, tree._seg_len
    rel = q[:, None, :] - a[None, :, :]
    t = np.clip(np.einsum("nmk,mk->nm", rel, u), 0.0, ln[None, :])
    diff = rel - t[..., None] * u[None, :, :]
    d2 = np.einsum("nmk,nmk->nm", diff, diff)
    j = np.argmin(d2, axis=1)
    rows = np.arange(len(q))
    return j, t[rows, j], np.sqrt(d2[rows, j])


@pytest.mark.parametrize("seed, steps", [(0, 300), (1, 300), (2, 300), (3, 30)])
def test_the_search_gives_the_einsums_answer_bit_for_bit(seed, steps):
    """Trees above the size where only the near segments are searched, and one below
    (every segment searched, by coordinate instead of the einsums)."""
    rng = np.random.default_rng(seed)
    tree = _wiggly_tree(rng, steps)
    assert (len(tree._seg_a) > _PREFILTER_SEGMENTS) == (steps == 300)
    vertices = np.concatenate([tree._seg_a, tree._seg_b])
    q = np.concatenate([
        vertices[rng.integers(0, len(vertices), 200)] + rng.normal(scale=2.0, size=(200, 3)),
        vertices[rng.integers(0, len(vertices), 50)],            # on a vertex: a tie
        0.5 * (tree._seg_a[:30] + tree._seg_b[:30]),             # on a midpoint
        vertices[rng.integers(0, len(vertices), 50)] + rng.normal(scale=40.0, size=(50, 3)),
        np.array([[1e4, -1e4, 5e3]]),                             # far from everything
    ])
    for batch in (q, q[:1], q[200:260], q[::7]):
        got = tree.closest(batch)
        j, t, d = _closest_everywhere(tree, batch)
        np.testing.assert_array_equal(got.branch_index, tree._seg_branch[j])
        np.testing.assert_array_equal(got.distance, d)
        np.testing.assert_array_equal(got.arclength, tree._seg_s0[j] + t)
        np.testing.assert_array_equal(got.point, tree._seg_a[j] + t[:, None] * tree._seg_dir[j])
        np.testing.assert_array_equal(got.tangent, tree._seg_dir[j])


def test_a_restricted_search_gives_the_same_values_as_before():
    tree = _wiggly_tree(np.random.default_rng(5))
    mask = tree._seg_branch == tree.index("L1")
    rng = np.random.default_rng(6)
    q = tree._seg_a[mask][rng.integers(0, mask.sum(), 40)] + rng.normal(scale=3.0, size=(40, 3))
    got = tree.closest_on_branch(q, "L1")
    idx = np.flatnonzero(mask)
    a, u, ln = tree._seg_a[idx], tree._seg_dir[idx], tree._seg_len[idx]
    rel = q[:, None, :] - a[None, :, :]
    t = np.clip(np.einsum("nmk,mk->nm", rel, u), 0.0, ln[None, :])
    diff = rel - t[..., None] * u[None, :, :]
    d2 = np.einsum("nmk,nmk->nm", diff, diff)
    j = np.argmin(d2, axis=1)
    np.testing.assert_array_equal(got.distance, np.sqrt(d2[np.arange(len(q)), j]))
    np.testing.assert_array_equal(got.tangent, u[j])
