"""jaxvs: JAX simulator of tracking adaptive impedance robot control with visual feedback.

Mut, Nasisi, Carelli, Kuchen, "Tracking adaptive impedance robot control with visual
feedback". The whole closed loop is one pure step under ``lax.scan``: jit-compiled,
vmap-able over any array leaf of a :class:`Scenario`, and differentiable.

The package, by concept (docs/model.md gives the equations):

- :mod:`jaxvs.model`: one module per stage of the loop: the arm (``robot``, the interface;
  ``dynamics``, ``kinematics``, ``two_link``, the paper's; ``planar``, the n-link arm),
  ``camera``, the object's ``target`` path, the velocity ``filters``, ``impedance``
  (obstacle, fictitious force, impedance filter), ``controller``,
  ``adaptation``, ``features``, ``sensor``, ``actuator`` and the compared ``baselines``;
- :mod:`jaxvs.sim`: the ``scenario`` and its ``validation``, the ``closed_loop`` right-hand
  side, the ``digital`` controller, the ``integrators``, the ``rollout`` and its ``status``
  codes, batches of scenarios (``batch``);
- :mod:`jaxvs.studies`: Monte Carlo and grid studies streamed over devices, uncertainty
  models and study axes; :mod:`jaxvs.tuning`: gradient-based tuning with optax;
  :mod:`jaxvs.analysis`: the Section 5 checks and the sensitivity analysis;
  :mod:`jaxvs.plots`: the figures; :mod:`jaxvs.cli`: the ``jaxvs`` command;
- ``jaxvs._speed``: the speed devices (fusion points, the reverse-mode guard, a fast float32
  sine, batch tiles), none of them part of the model.

Importing ``jaxvs`` has no side effects (no matplotlib, optax, scipy or tqdm):
:mod:`jaxvs.studies`, :mod:`jaxvs.tuning`, :mod:`jaxvs.analysis`, :mod:`jaxvs.plots` and the
names re-exported from them load on first use.
"""

import importlib as _importlib

from . import control as control
from . import model as model
from . import sim as sim
from ._pytree import array_field as array_field
from ._pytree import static_field as static_field
from ._memory import release_programs as release_programs
from ._speed import compiler_options as compiler_options
from ._version import __version__ as __version__
from .control import AdaptiveLaw as AdaptiveLaw
from .control import AdaptiveState as AdaptiveState
from .control import Controller as Controller
from .control import IBVS as IBVS
from .control import Observation as Observation
from .control import reference_rates as reference_rates
from .errors import ControllerError as ControllerError
from .errors import JaxvsError as JaxvsError
from .errors import ScenarioError as ScenarioError
from .errors import StatusError as StatusError
from .errors import StudyError as StudyError
from .errors import TheoryError as TheoryError
from .errors import TuningError as TuningError
from .errors import UncertaintyError as UncertaintyError
from .model import adaptation as adaptation
from .model import baselines as baselines
from .model import camera as camera
from .model import controller as controller
from .model import dynamics as dynamics
from .model import impedance as impedance
from .model.actuator import Actuator as Actuator
from .model.planar.params import PlanarArm as PlanarArm
from .model.planar.params import planar_arm as planar_arm
from .model.camera import Camera as Camera
from .model.controller import Gains as Gains
from .model.dynamics import Plant as Plant
from .model.dynamics import theta_from_plant as theta_from_plant
from .model.features import Pattern as Pattern
from .model.features import square_pattern as square_pattern
from .model.impedance import ForceMode as ForceMode
from .model.impedance import Obstacle as Obstacle
from .model.impedance import Wall as Wall
from .model.sensor import Sensor as Sensor
from .model.target import CirclePath as CirclePath
from .model.target import LinePath as LinePath
from .model.target import line_path as line_path
from .sim.closed_loop import State as State
from .sim.digital import ControlUpdate as ControlUpdate
from .sim.integrators import Integrator as Integrator
from .sim.rollout import Metrics as Metrics
from .sim.rollout import Rollout as Rollout
from .sim.rollout import simulate as simulate
from .sim.scenario import Scenario as Scenario
from .sim.scenario import contour_scenario as contour_scenario
from .sim.scenario import paper_scenario as paper_scenario
from .sim.scenario import realistic_scenario as realistic_scenario
from .sim.scenario import three_link_scenario as three_link_scenario
from .sim.scenario import validate as validate
from .sim.scenario import wall_scenario as wall_scenario
from .sim.status import Status as Status
from .sim.status import describe_status as describe_status


_LAZY_MODULES = {"analysis": "analysis", "cli": "cli", "plots": "plots", "studies": "studies",
                 "tuning": "tuning"}
_LAZY_NAMES = {
    "Fixed": "studies.uncertainty",
    "LogNormal": "studies.uncertainty",
    "Normal": "studies.uncertainty",
    "Objective": "tuning",
    "StudyResult": "studies",
    "TuneResult": "tuning",
    "UncertaintyModel": "studies.uncertainty",
    "Uniform": "studies.uncertainty",
    "best_point": "studies",
    "evaluate": "tuning",
    "gain_grid": "studies",
    "grid_search": "tuning",
    "grid_table": "studies",
    "init_distributed": "studies",
    "monte_carlo": "studies",
    "pattern_scenario": "presets",
    "plant_batch": "studies",
    "run_study": "studies",
    "simulate_runs": "studies",
    "summarize": "studies",
    "tune": "tuning",
    "worst_runs": "studies",
}


# Every public name, for ``from jaxvs import *`` and for the API reference (docs/api.md has a
# ``jaxvs.<name>`` entry for each; ``tests/test_api_docs.py``). Not in it: ``__version__``, and
# the modules ``errors`` and ``presets`` (their names are exported one by one).
__all__ = [
    # the package's parts, and the model's stages (``jaxvs.camera`` is ``jaxvs.model.camera``)
    "model", "sim", "control", "studies", "tuning", "analysis", "plots", "cli",
    "adaptation", "baselines", "camera", "controller", "dynamics", "impedance",
    # a run
    "Scenario", "paper_scenario", "realistic_scenario", "contour_scenario", "wall_scenario",
    "three_link_scenario", "pattern_scenario", "square_pattern", "line_path", "validate",
    "simulate", "Rollout", "Metrics", "State", "Status", "describe_status",
    "compiler_options", "release_programs",
    # the control law (docs/guides/custom_controller.md)
    "Controller", "Observation", "AdaptiveLaw", "AdaptiveState", "IBVS", "reference_rates",
    "static_field", "array_field",
    # the scenario's parts
    "Plant", "theta_from_plant", "PlanarArm", "planar_arm", "Camera", "CirclePath", "LinePath",
    "Obstacle", "Wall", "Gains", "Pattern", "Sensor", "Actuator",
    # the static options
    "ForceMode", "Integrator", "ControlUpdate",
    # errors
    "JaxvsError", "ScenarioError", "ControllerError", "StatusError", "UncertaintyError",
    "StudyError", "TuningError", "TheoryError",
    # studies (loaded on first use)
    "monte_carlo", "gain_grid", "run_study", "StudyResult", "simulate_runs", "plant_batch",
    "summarize", "worst_runs", "grid_table", "best_point", "init_distributed",
    "UncertaintyModel", "Uniform", "Normal", "LogNormal", "Fixed",
    # tuning (loaded on first use)
    "tune", "TuneResult", "Objective", "evaluate", "grid_search",
]


def __getattr__(name):
    if name in _LAZY_MODULES:
        return _importlib.import_module(f".{_LAZY_MODULES[name]}", __name__)
    if name in _LAZY_NAMES:
        return getattr(_importlib.import_module(f".{_LAZY_NAMES[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY_MODULES) | set(_LAZY_NAMES))
