"""Gradient-based tuning of the controller gains through the whole closed loop.

``parametrization``: which gains are tuned (:func:`tunable_gains`: the law's and the filters'
leaves, by short or dotted name) and how they stay positive (:func:`parametrize`,
:class:`GainSpec`); ``objective``: the masked batch objective and its gradient
(:class:`Objective`, :class:`BatchObjective`, :func:`evaluate`); ``training``: the optax loop
(:func:`tune`, :func:`make_optimizer`); ``baseline``: the grid-search baseline run as a study
(:func:`grid_search`); ``staged``: the staged tuner, the held-out evaluation and the
diagnosis for the realistic loop; ``report``: what a tuning run writes. Monte Carlo plants
for robust tuning: :func:`plant_batch`.
"""

from ..sim.batch import batch_scenarios as batch_scenarios
from ..errors import TuningError as TuningError
from ..studies.monte_carlo import plant_batch as plant_batch
from .baseline import grid_counts as grid_counts
from .baseline import grid_search as grid_search
from .objective import AUTO_FORWARD_MAX as AUTO_FORWARD_MAX
from .objective import MODES as MODES
from .objective import BatchObjective as BatchObjective
from .objective import Objective as Objective
from .objective import evaluate as evaluate
from .objective import tuning_batch as tuning_batch
from .parametrization import TRANSFORMS as TRANSFORMS
from .parametrization import TUNABLE as TUNABLE
from .parametrization import GainParametrization as GainParametrization
from .parametrization import GainSpec as GainSpec
from .parametrization import parametrize as parametrize
from .parametrization import tunable_gains as tunable_gains
from .training import TuneResult as TuneResult
from .training import make_optimizer as make_optimizer
from .training import tune as tune

__all__ = ["AUTO_FORWARD_MAX", "MODES", "TRANSFORMS", "TUNABLE", "BatchObjective",
           "GainParametrization", "GainSpec", "Objective", "TuneResult", "TuningError",
           "batch_scenarios", "evaluate", "grid_counts", "grid_search", "make_optimizer",
           "parametrize", "plant_batch", "tunable_gains", "tune", "tuning_batch"]
