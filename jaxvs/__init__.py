"""jaxvs: JAX simulator of tracking adaptive impedance robot control with visual feedback.

Mut, Nasisi, Carelli, Kuchen, "Tracking adaptive impedance robot control with visual
feedback". The whole closed loop is one pure step under ``lax.scan``: jit-compiled,
vmap-able over any array leaf of a :class:`Scenario`, and differentiable.

Importing ``jaxvs`` has no side effects (no matplotlib, optax or tqdm): :mod:`jaxvs.studies`,
:mod:`jaxvs.tuning`, :mod:`jaxvs.study_plots` and the names re-exported from them load on
first use.
"""

import importlib as _importlib

from . import camera as camera
from . import dynamics as dynamics
from .camera import Camera as Camera
from .closed_loop import State as State
from .controller import Gains as Gains
from .dynamics import Plant as Plant
from .dynamics import theta_from_plant as theta_from_plant
from .impedance import Obstacle as Obstacle
from .rollout import Metrics as Metrics
from .rollout import Rollout as Rollout
from .status import Status as Status
from .status import describe_status as describe_status
from .rollout import simulate as simulate
from ._fusion import compiler_options as compiler_options
from .scenario import Scenario as Scenario
from .errors import JaxvsError as JaxvsError
from .errors import ScenarioError as ScenarioError
from .errors import StudyError as StudyError
from .errors import StatusError as StatusError
from .errors import TheoryError as TheoryError
from .errors import TuningError as TuningError
from .scenario import paper_scenario as paper_scenario
from .scenario import realistic_scenario as realistic_scenario
from .scenario import contour_scenario as contour_scenario
from .scenario import wall_scenario as wall_scenario
from .features import Pattern as Pattern
from .features import square_pattern as square_pattern
from .sensor import Sensor as Sensor
from .actuator import Actuator as Actuator
from . import baselines as baselines
from .scenario import validate as validate
from .target import CirclePath as CirclePath
from .target import line_path as line_path
from .uncertainty import Fixed as Fixed
from .uncertainty import LogNormal as LogNormal
from .uncertainty import Normal as Normal
from .uncertainty import UncertaintyError as UncertaintyError
from .uncertainty import UncertaintyModel as UncertaintyModel
from .uncertainty import Uniform as Uniform

__version__ = "0.1.0"

_LAZY_MODULES = ("studies", "study_plots", "theory", "tuning")
_LAZY_NAMES = {
    "Objective": "tuning",
    "StudyResult": "studies",
    "TuneResult": "tuning",
    "best_point": "studies",
    "evaluate": "tuning",
    "gain_grid": "studies",
    "grid_search": "tuning",
    "grid_table": "studies",
    "init_distributed": "studies",
    "monte_carlo": "studies",
    "plant_batch": "studies",
    "run_study": "studies",
    "simulate_runs": "studies",
    "summarize": "studies",
    "tune": "tuning",
    "worst_runs": "studies",
}


def __getattr__(name):
    if name in _LAZY_MODULES:
        return _importlib.import_module(f".{name}", __name__)
    if name in _LAZY_NAMES:
        return getattr(_importlib.import_module(f".{_LAZY_NAMES[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY_MODULES) | set(_LAZY_NAMES))
