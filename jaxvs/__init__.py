"""jaxvs: JAX simulator of tracking adaptive impedance robot control with visual feedback.

Mut, Nasisi, Carelli, Kuchen, "Tracking adaptive impedance robot control with visual
feedback". The whole closed loop is one pure step under ``lax.scan``: jit-compiled,
vmap-able over any array leaf of a :class:`Scenario`, and differentiable.
"""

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
from .rollout import describe_status as describe_status
from .rollout import simulate as simulate
from .scenario import Scenario as Scenario
from .scenario import ScenarioError as ScenarioError
from .scenario import paper_scenario as paper_scenario
from .scenario import validate as validate
from .target import CirclePath as CirclePath

__version__ = "0.1.0"
