"""jaxvs: JAX simulator of tracking adaptive impedance robot control with visual feedback.

Mut, Nasisi, Carelli, Kuchen, "Tracking adaptive impedance robot control with visual
feedback". The whole closed loop is one pure step under ``lax.scan``: jit-compiled,
vmap-able over any array leaf of a :class:`Scenario`, and differentiable.
"""

from . import camera as camera
from . import dynamics as dynamics
from . import studies as studies
from . import study_plots as study_plots
from . import tuning as tuning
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
from .scenario import Scenario as Scenario
from .errors import JaxvsError as JaxvsError
from .errors import ScenarioError as ScenarioError
from .scenario import paper_scenario as paper_scenario
from .scenario import validate as validate
from .studies import StudyError as StudyError
from .studies import StudyResult as StudyResult
from .studies import best_point as best_point
from .studies import gain_grid as gain_grid
from .studies import grid_table as grid_table
from .studies import init_distributed as init_distributed
from .studies import monte_carlo as monte_carlo
from .studies import run_study as run_study
from .studies import simulate_runs as simulate_runs
from .studies import summarize as summarize
from .studies import worst_runs as worst_runs
from .target import CirclePath as CirclePath
from .tuning import Objective as Objective
from .tuning import TuneResult as TuneResult
from .tuning import TuningError as TuningError
from .tuning import evaluate as evaluate
from .tuning import grid_search as grid_search
from .tuning import plant_batch as plant_batch
from .tuning import tune as tune
from .uncertainty import Fixed as Fixed
from .uncertainty import LogNormal as LogNormal
from .uncertainty import Normal as Normal
from .uncertainty import UncertaintyError as UncertaintyError
from .uncertainty import UncertaintyModel as UncertaintyModel
from .uncertainty import Uniform as Uniform

__version__ = "0.1.0"
