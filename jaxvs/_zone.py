"""The r-zone rule of the study reports and their figures (one definition below both
:mod:`jaxvs.studies` and :mod:`jaxvs.plots`): a run "entered the zone" when its end effector
went deeper than a margin into the obstacle's r-zone (``Metrics.min_clearance``, eq. 1)."""

from __future__ import annotations

import numpy as np

from ._checks import is_finite_number
from .errors import StudyError

ZONE_MARGIN = 0.01  # m: a run "entered the zone" when min_clearance < obstacle.r - margin


def check_zone_margin(margin):
    """Raise :class:`~jaxvs.StudyError` unless ``margin`` is a finite number >= 0 (m)."""
    if not is_finite_number(margin) or margin < 0:
        raise StudyError(f"zone margin must be a finite number >= 0 (m), got {margin!r}")
    return float(margin)


def zone_entered(metrics, margin=ZONE_MARGIN):
    """Runs whose end effector went deeper than ``margin`` (m) into the obstacle's r-zone,
    ``min_clearance < obstacle.r - margin`` (bool (n,); False where the clearance is NaN)."""
    margin = check_zone_margin(margin)
    return np.asarray(metrics["min_clearance"]) < np.asarray(metrics["obstacle_r"]) - margin
