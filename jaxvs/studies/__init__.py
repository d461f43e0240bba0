"""Batched studies: Monte Carlo robustness and gain grids, streamed in chunks over devices.

``engine``: chunked streaming over every device with resume (:func:`run_study`; bitwise
independent of chunk size and device count, docs/bad_inputs.md), over ``programs`` (a chunk on
this process's devices, the compile cache), ``chunks`` (the study's folder: chunk files,
checksums, saved config), ``processes`` (``jax.distributed``) and ``executor`` (chunks as
the tasks of a Dask cluster or another executor, ``executor=``; the optional ``cluster``
extra, imported only when used);
``monte_carlo``: :class:`MonteCarlo`, :func:`monte_carlo` and the default uncertainty model;
``grid``: :class:`GainGrid`, :func:`gain_grid`; ``failures``: the step check and the failure
classes; ``reports``: headline figures, tables and the files of a study; ``labelled``: a
study's runs as a labelled ``xarray.Dataset`` and its ``results.nc`` (the optional xarray
extra, imported only when used); ``camera``: the camera-timing study; ``compare``: the
controller comparison. Axes, gain sets and ranges are :mod:`jaxvs.studies.axes` (names
parsed by :mod:`jaxvs.sim.fields`: the gains' short names, ``controller.*`` leaves of any law,
every other leaf by its dotted name), batch helpers :mod:`jaxvs.sim.batch`.
"""

from ..sim.batch import concat as concat_batches
from ..errors import StudyError as StudyError
from .axes import parse_axes as parse_axes
from .axes import parse_axis_name as parse_axis_name
from .axes import parse_gain_name as parse_gain_name
from .axes import parse_range as parse_range
from .axes import set_gain as set_gain
from ..sim.rollout import METRIC_NAMES as METRIC_NAMES
from ..sim.rollout import TRAJECTORY_FIELDS as TRAJECTORY_FIELDS
from .engine import LANE as LANE
from .engine import StudyResult as StudyResult
from .engine import StudyWarning as StudyWarning
from .engine import constant_build as constant_build
from .engine import init_distributed as init_distributed
from .engine import numerics as numerics
from .engine import on_main as on_main
from .engine import run_study as run_study
from .engine import simulate_runs as simulate_runs
from .failures import FAILURE_CLASSES as FAILURE_CLASSES
from .failures import Failures as Failures
from .failures import check_failures as check_failures
from .failures import check_grid as check_grid
from .failures import classify as classify
from .failures import step_check as step_check
from .grid import GainGrid as GainGrid
from .grid import gain_grid as gain_grid
from .grid import grid_points as grid_points
from .monte_carlo import START_MARGIN as START_MARGIN
from .monte_carlo import MonteCarlo as MonteCarlo
from .monte_carlo import arm_default_model as arm_default_model
from .monte_carlo import default_model as default_model
from .monte_carlo import default_model_text as default_model_text
from .monte_carlo import monte_carlo as monte_carlo
from .monte_carlo import plant_batch as plant_batch
from .monte_carlo import plant_fields as plant_fields
from .monte_carlo import plant_model as plant_model
from .monte_carlo import replay as replay
from .reports import BEST_CRITERION as BEST_CRITERION
from .reports import PERCENTILES as PERCENTILES
from .reports import WORST_RULE as WORST_RULE
from .reports import REPORT_METRICS as REPORT_METRICS
from .reports import ZONE_MARGIN as ZONE_MARGIN
from .reports import best_point as best_point
from .reports import grid_table as grid_table
from .reports import percentiles_table as percentiles_table
from .reports import run_record as run_record
from .reports import runs_table as runs_table
from .reports import summarize as summarize
from .reports import table_csv as table_csv
from .reports import worst_runs as worst_runs
from .reports import zone_entered as zone_entered

__all__ = ["BEST_CRITERION", "FAILURE_CLASSES", "LANE", "METRIC_NAMES", "PERCENTILES",
           "REPORT_METRICS", "START_MARGIN", "TRAJECTORY_FIELDS", "WORST_RULE", "ZONE_MARGIN",
           "Failures", "GainGrid", "MonteCarlo", "StudyError", "StudyResult", "StudyWarning",
           "arm_default_model", "best_point", "check_failures", "check_grid", "classify",
           "concat_batches", "constant_build", "default_model", "default_model_text",
           "gain_grid", "grid_points", "grid_table", "init_distributed", "monte_carlo",
           "numerics", "on_main", "parse_axes", "parse_axis_name", "parse_gain_name",
           "parse_range", "percentiles_table", "plant_batch", "plant_fields", "plant_model",
           "replay", "run_record", "run_study", "runs_table", "set_gain", "simulate_runs",
           "step_check", "summarize", "table_csv", "worst_runs", "zone_entered"]
