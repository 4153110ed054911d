"""Airway maps from patient data: a segmentation or a surface mesh becomes a sound
mesh and an unnamed centerline tree (naming is a separate step).

- :mod:`~breathvl.airway.build.volume`: masks and their affine (NIfTI, arrays,
  voxelized meshes), cleaning.
- :mod:`~breathvl.airway.build.surface`: marching cubes, smoothing, decimation.
- :mod:`~breathvl.airway.build.skeleton`: skeleton, branch graph, centerline tree
  (the graph steps in :mod:`~breathvl.airway.build.skeleton_graph`,
  :mod:`~breathvl.airway.build.graph_topology`, :mod:`~breathvl.airway.build.graph_geometry`
  and :mod:`~breathvl.airway.build.branch_polylines`).
- :mod:`~breathvl.airway.build.checks`: units, tree-likeness, lobar level.
- :mod:`~breathvl.airway.build.pipeline`: the whole path from a file or a mesh.
"""

from breathvl.airway.build.checks import check_tree, trachea_width, tree_checks, tree_extent
from breathvl.airway.build.pipeline import (
    build_from_mesh,
    build_from_segmentation,
    build_from_volume,
)
from breathvl.airway.build.skeleton import SkeletonReport, SkeletonSettings, centerline_tree
from breathvl.airway.build.surface import mesh_from_volume
from breathvl.airway.build.volume import (
    AirwayVolume,
    CleanReport,
    clean_mask,
    load_segmentation,
    voxelize_mesh,
)

__all__ = [
    "AirwayVolume", "CleanReport", "SkeletonReport", "SkeletonSettings", "build_from_mesh",
    "build_from_segmentation", "build_from_volume", "centerline_tree", "check_tree",
    "clean_mask", "load_segmentation", "mesh_from_volume", "trachea_width",
    "tree_checks", "tree_extent", "voxelize_mesh",
]
