"""The knobs of the airway segmentation (:func:`breathvl.ct.segment.segment_airway`;
the method and its units: :mod:`breathvl.ct.segment`'s docstring). HU, mm, mm3, mL
and seconds as each attribute says; voxel counts on the CT's grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from breathvl.ct.trachea_seed import SeedSettings


@dataclass(frozen=True)
class SegmentationSettings:
    """Knobs of :func:`~breathvl.ct.segment.segment_airway` (the method:
    :mod:`breathvl.ct.segment`'s docstring).

    Attributes:
        start_threshold_hu: round 0's threshold is at least this, HU.
        max_threshold_hu: highest threshold tried, HU.
        threshold_step_hu: threshold step between rounds, HU.
        explosion_factor: a front explodes when a layer exceeds this many times its
            smallest layer (PTK's explosion multiplier, 7).
        cross_section_factor: ... or this many times the layer size of the branch it
            grew from.
        wavefront_mm: depth of the wavefront split into pieces to find
            bifurcations, mm.
        min_front_mm3: floor of a front's smallest layer, mm3 (noise in a thin
            bronchus does not count as an explosion).
        smoothing_sigma_mm: Gaussian smoothing of the CT before the thresholds, mm
            (half a voxel of a 1.5 mm CT; none along axes where it is under a
            quarter of a voxel, so thick voxels keep their few lumen voxels).
        noise_margin: ... and at least the trachea's air (the median of the
            smoothed HU in the seed's cross-section) plus this many times its noise
            (1.4826 times the median distance below the median of the darker half),
            so that noise does not riddle the lumen.
        max_lung_fraction: no threshold admits more than this fraction of the lung's
            voxels (the HU of that percentile of the smoothed lung, below
            ``body_hu``, caps the thresholds).
        round_explosion_factor: a round (after the first two) that adds more than
            this many times the median volume the rounds since round 0 added is
            undone and ends the growth ...
        round_min_ml: ... when it adds more than this many mL, too.
        half_maximum_rim: add the lumen's outer voxels that are more air than what
            lies beyond them (step 5 of :mod:`breathvl.ct.segment`'s docstring).
        closing_radius: binary closing of the result, voxels (0: none).
        max_generations: fronts deeper than this many splits stop (a runaway
            growth in the parenchyma splits without end).
        max_fronts: fronts created at most, over all rounds.
        time_limit_s: no new round starts after this many seconds.
        seed: how the trachea is found.
    """

    start_threshold_hu: float = -950.0
    max_threshold_hu: float = -800.0
    threshold_step_hu: float = 10.0
    explosion_factor: float = 7.0
    cross_section_factor: float = 3.0
    wavefront_mm: float = 5.0
    min_front_mm3: float = 6.0
    smoothing_sigma_mm: float = 0.75
    noise_margin: float = 3.0
    max_lung_fraction: float = 0.1
    round_explosion_factor: float = 2.0
    round_min_ml: float = 0.5
    half_maximum_rim: bool = True
    closing_radius: int = 1
    max_generations: int = 40
    max_fronts: int = 200_000
    time_limit_s: float = 120.0
    seed: SeedSettings = field(default_factory=SeedSettings)
