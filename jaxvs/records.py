"""Names of a run's records, read off the dataclasses that hold them: the summary metrics
(:class:`~jaxvs.Metrics`) and the trajectory fields of a :class:`~jaxvs.Rollout`."""

from __future__ import annotations

import dataclasses

from .rollout import Metrics, Rollout

METRIC_NAMES = tuple(f.name for f in dataclasses.fields(Metrics))
TRAJECTORY_FIELDS = tuple(f.name for f in dataclasses.fields(Rollout)
                          if f.name not in ("final", "metrics"))
