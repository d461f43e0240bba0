"""Control laws as objects (docs/guides/custom_controller.md): the interface
(:class:`Controller`, the :class:`Observation` a law reads), the paper's law
(:class:`AdaptiveLaw`), kinematic IBVS (:class:`IBVS`) and the reference rates of eq. (14)–(17)
in array form (:func:`reference_rates`) for laws of your own."""

from .ibvs import IBVS as IBVS
from .interface import Controller as Controller
from .interface import Observation as Observation
from .interface import Reading as Reading
from .interface import observe as observe
from .paper import AdaptiveLaw as AdaptiveLaw
from .paper import AdaptiveState as AdaptiveState
from .reference import reference_rates as reference_rates
