"""The speed devices: every trick that makes the closed loop fast, and nothing physical.

The model (:mod:`jaxvs.model`) and the simulation (:mod:`jaxvs.sim`) use them through this
interface only. Each is explained where it is defined, with what it bought
(``docs/history/speed_work.md`` and ``docs/performance.md`` have the measurements) and how
to delete it:

- ``fusion``: :func:`materialize` and :func:`materialize_step`, fusion points (one XLA
  kernel computes a set of values once), and :func:`compiler_options` (XLA options for a
  CPU);
- ``guard``: :func:`finite_cotangents`, which keeps a failed run's reverse pass from making
  a batch's gradient NaN (this one is for correctness of gradients, not speed);
- ``remat``: :func:`remat` and :func:`keep`, what a checkpointed step recomputes in the
  reverse pass and what it stores, and :func:`segment`, the tuner's segments;
- ``fastmath``: :func:`sincos`, a vectorisable float32 sine and cosine;
- ``tiles``: :func:`tiled`, batches in cache-sized tiles under ``vmap`` on a CPU, and
  :func:`spread`, per-run tangents and carries for shared inputs.
"""

from .fastmath import sincos as sincos
from .fusion import NAME as NAME
from .fusion import compiler_options as compiler_options
from .fusion import materialize as materialize
from .fusion import materialize_step as materialize_step
from .guard import finite_cotangents as finite_cotangents
from .remat import keep as keep
from .remat import remat as remat
from .remat import segment as segment
from .tiles import TILE as TILE
from .tiles import spread as spread
from .tiles import tiled as tiled
