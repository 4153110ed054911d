"""The anatomical template: nominal adult airway anatomy down to the segmental
bronchi (topology, lengths, radii, directions). The map builder names trees
after it (:mod:`breathvl.airway.naming.template`) and the simulator perturbs it
into phantoms (:mod:`breathvl.sim.phantom`).

Directions are in the RAS patient frame (+x right, +y anterior, +z superior) and
are unit-normalized on use. Lengths and radii (lumen, mm) are typical adult values
compiled from standard bronchoscopy anatomy (trachea 10-12 cm long and 16-20 mm
wide; right main bronchus short, wide and steep, about 25 degrees from the
tracheal axis; left main bronchus about 4.5-5 cm long at about 45 degrees;
lobar bronchi 8-12 mm wide; segmental bronchi 5-7 mm wide).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class NominalBranch:
    """One named branch of the nominal tree.

    Attributes:
        name: anatomical name (SPEC.md).
        parent: parent's name, None for the trachea.
        length: centerline length, mm.
        radius: lumen radius at the branch start, mm.
        direction: (x, y, z) RAS direction of the branch, not normalized.
    """

    name: str
    parent: str | None
    length: float
    radius: float
    direction: tuple[float, float, float]


NOMINAL_TREE: tuple[NominalBranch, ...] = (
    NominalBranch("Trachea", None, 110.0, 9.0, (0.0, -0.12, -1.0)),
    NominalBranch("RMB", "Trachea", 22.0, 7.0, (0.45, -0.08, -0.89)),
    NominalBranch("LMB", "Trachea", 46.0, 6.0, (-0.72, -0.12, -0.68)),
    # right upper lobe
    NominalBranch("RUL", "RMB", 12.0, 4.8, (0.95, -0.05, 0.30)),
    NominalBranch("RB1", "RUL", 12.0, 2.9, (0.25, -0.05, 1.0)),
    NominalBranch("RB2", "RUL", 13.0, 2.8, (0.55, -0.75, 0.35)),
    NominalBranch("RB3", "RUL", 13.0, 2.9, (0.55, 0.80, -0.05)),
    # bronchus intermedius, middle and lower lobes
    NominalBranch("RIB", "RMB", 25.0, 5.4, (0.12, -0.12, -1.0)),
    NominalBranch("RML", "RIB", 14.0, 3.6, (0.30, 0.80, -0.50)),
    NominalBranch("RB4", "RML", 12.0, 2.6, (0.85, 0.50, -0.30)),
    NominalBranch("RB5", "RML", 12.0, 2.6, (-0.15, 0.80, -0.60)),
    NominalBranch("RLL", "RIB", 14.0, 4.8, (0.10, -0.15, -1.0)),
    NominalBranch("RB6", "RLL", 12.0, 3.0, (0.25, -1.0, 0.10)),
    NominalBranch("RB7", "RLL", 14.0, 2.6, (-0.45, 0.10, -1.0)),
    NominalBranch("RB8", "RLL", 15.0, 2.8, (0.35, 0.70, -0.80)),
    NominalBranch("RB9", "RLL", 15.0, 2.8, (0.85, -0.10, -0.65)),
    NominalBranch("RB10", "RLL", 15.0, 2.8, (0.20, -0.75, -0.80)),
    # left upper lobe and lingula
    NominalBranch("LUL", "LMB", 12.0, 5.0, (-0.65, 0.45, 0.40)),
    NominalBranch("LB1+2", "LUL", 14.0, 3.0, (-0.30, -0.40, 1.0)),
    NominalBranch("LB3", "LUL", 13.0, 2.9, (-0.50, 0.85, 0.15)),
    NominalBranch("LLB", "LUL", 15.0, 3.4, (-0.40, 0.75, -0.60)),
    NominalBranch("LB4", "LLB", 12.0, 2.5, (-0.85, 0.45, -0.30)),
    NominalBranch("LB5", "LLB", 12.0, 2.5, (-0.25, 0.65, -0.80)),
    # left lower lobe
    NominalBranch("LLL", "LMB", 12.0, 4.6, (-0.30, -0.20, -1.0)),
    NominalBranch("LB6", "LLL", 12.0, 3.0, (-0.25, -1.0, 0.10)),
    NominalBranch("LB8", "LLL", 15.0, 2.8, (-0.35, 0.70, -0.80)),
    NominalBranch("LB9", "LLL", 15.0, 2.8, (-0.85, -0.10, -0.65)),
    NominalBranch("LB10", "LLL", 15.0, 2.8, (-0.20, -0.75, -0.80)),
)

SEGMENTAL = tuple(b.name for b in NOMINAL_TREE if b.name[:2] in ("RB", "LB"))
