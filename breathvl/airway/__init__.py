"""Airway maps: surface mesh, named centerline tree, landmark points, IO, checks."""

from breathvl.airway.map import AirwayMap, VisibleLandmark
from breathvl.airway.tree import Branch, CenterlineTree, ClosestPoints

__all__ = ["AirwayMap", "Branch", "CenterlineTree", "ClosestPoints", "VisibleLandmark"]
