"""The anatomical template the names come from: the standard airway topology down
to the segmental bronchi, with a direction prior per branch.

Topology and nominal lengths: :data:`breathvl.airway.anatomy.NOMINAL_TREE` (Trachea;
RMB -> RUL (RB1-3), RIB -> RML (RB4-5), RLL (RB6-10); LMB -> LUL (LB1+2, LB3,
LLB -> LB4-5), LLL (LB6, LB8-10)).

Direction priors, RAS (+x patient's right, +y anterior, +z superior), unit:

* ``direction``: the branch's own direction, the normalized blend
  ``unit(nominal) + SCHEMA_WEIGHT * unit(schema)`` of the nominal anatomy and the
  typical vectors of the LiquidFun airway classification schema
  (``classification_tree_schema.yaml``, transcribed in :data:`SCHEMA_VECTORS`; its
  axes are (inferior, posterior, left), so RAS = (-v[2], -v[1], -v[0])). Schema
  vectors that contradict the standard anatomy (RB4 and RB5 both lateral) are left
  out, and so are its grouped nodes (RB7+8+9+10, ...).
* ``subtree_direction``: from the branch start, the mean of the unit vectors to the
  distal ends of the segmental branches below it, in the nominal geometry (each
  nominal branch laid out along its direction with its length). For a segmental
  branch it equals ``direction``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from breathvl.airway.anatomy import NOMINAL_TREE

FloatArray = NDArray[np.float64]

MAIN = ("RMB", "LMB")
LOBAR = ("RUL", "RIB", "RML", "RLL", "LUL", "LLB", "LLL")
SEGMENTAL = ("RB1", "RB2", "RB3", "RB4", "RB5", "RB6", "RB7", "RB8", "RB9", "RB10",
             "LB1+2", "LB3", "LB4", "LB5", "LB6", "LB8", "LB9", "LB10")

#: weight of the schema's vectors against the nominal directions (0 = nominal only)
SCHEMA_WEIGHT = 0.35

#: typical direction vectors of ``liquidfun-airway/classification_tree_schema.yaml``,
#: in the schema's axes (inferior, posterior, left); keys are our names.
SCHEMA_VECTORS: dict[str, tuple[float, float, float]] = {
    "RMB": (28.5, 5.0, -23.0), "LMB": (70.5, 8.0, 60.0),
    "RUL": (-13.5, -1.0, -18.0), "RB1": (-23.0, -5.0, -1.0), "RB2": (-7.5, 9.5, -26.5),
    "RB3": (8.5, -18.5, -12.5), "RIB": (46.5, 10.0, -9.0), "RML": (17.5, -21.5, -13.5),
    "RLL": (34.0, 2.0, -7.5), "RB6": (8.0, 15.0, -12.0), "RB7": (32.0, -8.5, 2.0),
    "RB8": (14.5, -3.0, -11.5), "RB9": (21.0, 8.0, -12.0), "RB10": (12.5, 7.5, 5.5),
    "LUL": (-15.5, -9.0, 22.5), "LLB": (23.5, -19.0, 16.5), "LB1+2": (-21.0, 3.0, 1.0),
    "LB3": (-4.0, -7.0, 10.0), "LB4": (1.80, -7.15, 15.31), "LB5": (24.00, -11.50, 14.33),
    "LLL": (19.0, 8.5, 13.5), "LB6": (-1.0, 10.5, 3.5), "LB8": (10.0, -7.5, 10.0),
    "LB9": (31.0, -2.5, 16.0), "LB10": (34.66, 10.0, 8.66),
}


def schema_to_ras(v: tuple[float, float, float]) -> FloatArray:
    """A schema vector (inferior, posterior, left) as a RAS unit vector."""
    ras = np.array([-v[2], -v[1], -v[0]], dtype=np.float64)
    return ras / np.linalg.norm(ras)


def _unit(v: FloatArray) -> FloatArray:
    return v / np.linalg.norm(v)


@dataclass(frozen=True)
class TemplateBranch:
    """One branch of the template.

    Attributes:
        name: anatomical name (SPEC.md).
        parent: the parent's name, ``None`` for the trachea.
        children: template children, in the standard order.
        level: ``trachea``, ``main``, ``lobar`` or ``segmental``.
        direction: (3,) unit RAS prior of the branch's own direction.
        subtree_direction: (3,) unit RAS prior of the direction from the branch
            start to its segmental ends (see the module docstring).
        length: nominal length of the branch itself, mm.
        path_length: nominal length from the branch start to its farthest
            segmental end, mm.
        radius: nominal lumen radius at the branch start, mm.
    """

    name: str
    parent: str | None
    children: tuple[str, ...]
    level: str
    direction: FloatArray
    subtree_direction: FloatArray
    length: float
    path_length: float
    radius: float


def _level(name: str) -> str:
    if name == "Trachea":
        return "trachea"
    if name in MAIN:
        return "main"
    return "lobar" if name in LOBAR else "segmental"


def build_template(schema_weight: float = SCHEMA_WEIGHT) -> dict[str, TemplateBranch]:
    """The template, keyed by name, in the order of ``NOMINAL_TREE``."""
    nominal = {nb.name: nb for nb in NOMINAL_TREE}
    kids: dict[str, list[str]] = {nb.name: [] for nb in NOMINAL_TREE}
    for nb in NOMINAL_TREE:
        if nb.parent is not None:
            kids[nb.parent].append(nb.name)
    start: dict[str, FloatArray] = {}
    end: dict[str, FloatArray] = {}
    for nb in NOMINAL_TREE:  # parents come first
        s = np.zeros(3) if nb.parent is None else end[nb.parent]
        start[nb.name] = s
        end[nb.name] = s + nb.length * _unit(np.asarray(nb.direction, dtype=np.float64))

    def leaves(name: str) -> list[str]:
        return [name] if not kids[name] else [x for c in kids[name] for x in leaves(c)]

    def path_length(name: str) -> float:
        return nominal[name].length + max((path_length(c) for c in kids[name]), default=0.0)

    out: dict[str, TemplateBranch] = {}
    for nb in NOMINAL_TREE:
        own = _unit(np.asarray(nb.direction, dtype=np.float64))
        if nb.name in SCHEMA_VECTORS and schema_weight > 0:
            own = _unit(own + schema_weight * schema_to_ras(SCHEMA_VECTORS[nb.name]))
        sub = _unit(np.mean([_unit(end[leaf] - start[nb.name]) for leaf in leaves(nb.name)],
                            axis=0))
        if not kids[nb.name]:
            sub = own
        out[nb.name] = TemplateBranch(
            name=nb.name, parent=nb.parent, children=tuple(kids[nb.name]),
            level=_level(nb.name), direction=own, subtree_direction=sub,
            length=nb.length, path_length=path_length(nb.name), radius=nb.radius)
    return out


def group_direction(template: dict[str, TemplateBranch], names: frozenset[str]
                    ) -> FloatArray:
    """(3,) unit RAS prior for a common trunk of several template branches: the
    mean of their subtree directions."""
    return _unit(np.sum([template[n].subtree_direction for n in names], axis=0))


def trunk_name(template: dict[str, TemplateBranch], names: frozenset[str]) -> str:
    """The name of a common trunk of several segmental (or lobar) branches, in the
    schema's style: ``RB9+10``, ``RB7+8+9+10``, ``LB1+2+3``; other groups join the
    full names (``RML+RB6``). Members are in template order."""
    order = list(template)
    members = sorted(names, key=order.index)
    prefixes = {m[:2] for m in members}
    if len(prefixes) == 1 and all(template[m].level == "segmental" for m in members):
        return members[0][:2] + "+".join(m[2:] for m in members)
    return "+".join(members)
