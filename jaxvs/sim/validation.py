"""Validation of scenarios (docs/model.md §8): every bad value is refused with a message that
names the field and its valid range, before anything is traced or compiled; under ``jit`` /
``vmap``, where values cannot raise, :func:`traced_validity` gives the same checks as one
boolean (the rollout then flags the run ``Status.INVALID_INPUT``). Static fields are always
checked (:func:`validate_static`)."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..model.controller import CONTROLLERS, GAIN_SHAPES
from .digital import CONTROL_UPDATES
from ..errors import ScenarioError
from ..model.filters import velocity_filter_poles
from ..model.impedance import FORCE_MODES, OBSTACLE_KINDS, impedance_poles
from .integrators import INTEGRATORS
from ..model.arm import arm_n, validate_arm
from .scenario import (DTYPES, FIELD_DEFAULTS, FIELD_SHAPES, JOINT_FIELDS, Scenario,  # noqa: F401
                       _field_values, field_shapes, is_arm)
from ..model.target import PATH_KINDS

# Effects of real hardware (docs/model.md §11), modelled only when Scenario.hardware is on.
_HARDWARE = ("sensor.quantize", "sensor.image_size", "actuator.tau_max",
             "plant.friction_viscous", "plant.friction_coulomb", "plant.payload_step")
_POSITIVE = ("plant.m1", "plant.m2", "plant.lc1", "plant.lc2", "plant.I1", "plant.I2",
             "plant.l1", "plant.l2", "camera.focal", "camera.scale", "camera.depth",
             "camera_model.focal", "camera_model.scale", "camera_model.depth", "obstacle.r",
             "gains.Mm", "gains.Bb", "gains.Kk", "gains.b0", "gains.b1", "max_joint_speed",
             "sensor.image_size", "actuator.tau_max")
_NONNEGATIVE = ("plant.gravity", "plant.payload", "plant.payload_step", "plant.payload_time",
                "plant.friction_viscous", "plant.friction_coulomb", "path.radius",
                "obstacle.radius", "obstacle.stiffness", "sensor.frame_rate", "sensor.latency",
                "sensor.pixel_noise", "transient", "min_det_rel")
_MAY_BE_INF = ("sensor.image_size", "actuator.tau_max")  # +inf: unbounded
_POS_DEF = ("gains.Lambda", "gains.K")
_POS_SEMIDEF = ("gains.Gamma", "gains.L")  # Gamma = 0: no adaptation (jaxvs.model.baselines)
MIN_DIRECTION = 1e-6  # smallest |obstacle.normal| of a wall, |path.direction| of a line path
# The loop's step index is an int32 (``t = k dt``, ``lax.scan`` over ``arange(n, int32)``).
MAX_STEPS = 2**31 - 1
# Frames the latency ring buffer may hold (static ``Scenario.frame_buffer``). Each frame is
# one slot of the unrolled buffer: every tick writes and reads through all slots, so the
# program and its compile grow with the buffer, faster than linearly. Measured for one run of
# the realistic preset (jit of simulate, 0.05 s) on a loaded 2-core CPU: 4 slots compiled in
# 7 s (peak RSS 541 MiB), 64 in 13 s (836 MiB), 128 in 124 s (2.7 GB); 256 had passed 6 GB
# after 2 min; 501 (a 10 s latency at 50 Hz) took 8.5 GB and more than 200 s. 64 holds the
# camera study's default product grid (60 ms at 1 kHz: 61 frames).
MAX_FRAME_BUFFER = 64
ARM_LINKS = (2, 3)  # the closed loop's planar arms (docs/model.md §14)
_ARM_POSITIVE = ("plant.l", "plant.m", "plant.lc", "plant.I")


def _positive(sc):
    """The leaves that must be > 0: the paper's link parameters, or a planar arm's."""
    if not is_arm(sc.plant):
        return _POSITIVE
    return _ARM_POSITIVE + tuple(n for n in _POSITIVE if not n.startswith("plant."))


def _hardware_default(sc, name):
    """The value a hardware leaf keeps in the ideal loop (:data:`FIELD_DEFAULTS`; for a
    planar arm the same value at the arm's shape)."""
    d = FIELD_DEFAULTS[name]
    if not is_arm(sc.plant) or name not in JOINT_FIELDS and not name.startswith("plant."):
        return d
    return np.full(field_shapes(sc)[name], d.flat[0])


def _check_arm(sc):
    """Static checks of a planar arm's scenario (docs/model.md §14): n = 2 or 3, a pattern of
    m >= 2 points for three links, and the joint-sized leaves shaped by n."""
    validate_arm(sc.plant, "plant")
    n = arm_n(sc.plant)
    if n not in ARM_LINKS:
        raise ScenarioError(
            f"plant.l has n = {n} links: a planar arm of more than 3 links is redundant for a "
            f"planar camera pose (3 degrees of freedom: x, y and the camera angle); the closed "
            f"loop takes n = 2 or 3 (docs/model.md §14)")
    if n == 3 and (sc.pattern is None or sc.pattern.m < 2):
        got = "none" if sc.pattern is None else f"m = {sc.pattern.m}"
        raise ScenarioError(
            f"pattern: a three-link arm needs m >= 2 feature points (Scenario.pattern, "
            f"docs/model.md §10), got {got}: with one point J is 2 x 3 and cannot have full "
            f"column rank (the camera angle is not seen)")
    shapes = field_shapes(sc)
    for name, v in _field_values(sc):
        if name in JOINT_FIELDS:
            want, got = shapes[name], np.shape(v)
            if got[len(got) - len(want):] != want or len(got) < len(want):
                raise ScenarioError(
                    f"{name} must have shape {want} (plus leading batch axes) for a planar arm "
                    f"of n = {n} links (3n = {3 * n} parameters), got shape {got}")


def _directions(sc):
    """``[(field, what)]`` of the direction vectors the scenario's shapes use (normalised in
    the loop, so they must not vanish)."""
    out = []
    if sc.obstacle.kind == "wall":
        out.append(("obstacle.normal", "the wall's normal (obstacle.kind='wall')"))
    if sc.path.kind == "line":
        out.append(("path.direction", "the line path's direction (path.kind='line')"))
    return out


def _unused(sc):
    """Leaves the scenario's static shapes do not read (a circle's ``obstacle.normal``, a
    circle path's ``path.direction``): their values are not checked, so the default
    program is the one without them."""
    return ({"obstacle.normal"} if sc.obstacle.kind != "wall" else set()) | (
        {"path.direction"} if sc.path.kind != "line" else set())


def unread_fields(sc: Scenario) -> dict:
    """``{dotted field name: why}`` of the array leaves whose values the runs of ``sc`` never
    read: its static structure decides (the obstacle and path kinds, ``control_period``,
    ``hardware``, the pattern, ``controller``, ``force_mode``), so a value set there changes
    nothing. A study axis, a sampled field or a tuned gain on one of them is refused
    (:func:`check_read`). A field read only under some condition is listed only where that
    condition does not hold:

    - ``obstacle.normal``: read by a wall (``obstacle.kind='wall'``) only;
      ``obstacle.radius``: by a circle only (a wall is the line through its centre);
    - ``path.direction``: read by a line path (``path.kind='line'``) only;
    - ``sensor.frame_rate``, ``sensor.latency``: by a digital controller
      (``control_period > 0``) only;
    - the real-hardware leaves (quantisation, image size, torque limits, friction, the
      payload step and its time ``plant.payload_time``): with ``hardware=True`` only;
    - ``xi_d``: not with a pattern (``pattern.xi_d`` holds every point's desired image);
    - ``gains.Gamma``: not by the IBVS baseline (``controller='ibvs'``, no adaptation), nor
      ``gains.L`` there, except in the ``"rk4_held"`` update form of a digital controller,
      which applies the leakage ``-L theta^`` to the held estimate;
    - ``obstacle.stiffness``, ``gains.Mm``, ``gains.Bb``, ``gains.Kk``: not with
      ``force_mode='off'`` (no fictitious force: the impedance filter, started at rest, is
      never driven and ``xi_o`` stays 0)."""
    out = {}
    if sc.obstacle.kind != "wall":
        out["obstacle.normal"] = (f"read only by a wall obstacle (obstacle.kind='wall'); this "
                                  f"obstacle is a {sc.obstacle.kind}")
    else:
        out["obstacle.radius"] = ("read only by a circle obstacle; this obstacle is a wall "
                                  "(obstacle.kind='wall', the line through obstacle.center)")
    if sc.path.kind != "line":
        out["path.direction"] = (f"read only by a line path (path.kind='line'); this path is a "
                                 f"{sc.path.kind}")
    if not sc.control_period:
        for name in ("sensor.frame_rate", "sensor.latency"):
            out[name] = ("read only by a digital controller (control_period > 0, docs/model.md "
                         "§11); this scenario runs the continuous loop")
    if not sc.hardware:
        for name in _HARDWARE + ("plant.payload_time",):
            out[name] = ("read only with Scenario.hardware=True (the real-hardware effects, "
                         "docs/model.md §11); this scenario runs the paper's ideal loop")
    if sc.pattern is not None:
        out["xi_d"] = (f"not read with a pattern of feature points (docs/model.md §10): "
                       f"pattern.xi_d holds the desired images of its {sc.pattern.m} points")
    if sc.controller == "ibvs":
        why = ("not read by the IBVS baseline (controller='ibvs', docs/model.md §12), which "
               "does not adapt theta^")
        out["gains.Gamma"] = why
        if not (sc.control_period and sc.control_update == "rk4_held"):
            out["gains.L"] = why
    if sc.force_mode == "off":
        out["obstacle.stiffness"] = ("read only by the fictitious force; force_mode='off' "
                                     "applies none")
        for name in ("gains.Mm", "gains.Bb", "gains.Kk"):
            out[name] = ("not read with force_mode='off' (the fictitious force alone drives "
                         "the impedance filter: xi_o stays 0)")
    return out


def check_read(sc: Scenario, names, what, error=ScenarioError):
    """Raise ``error`` when a name of ``names`` (dotted fields, gains by their short name,
    entries as ``"plant.m[2]"``) is a leaf the scenario ``sc`` does not read
    (:func:`unread_fields`): ``"{what} 'NAME': FIELD is READ..., so ... changes nothing"``."""
    unread = unread_fields(sc)
    for name in names:
        field = str(name).strip().partition("[")[0]
        if field in GAIN_SHAPES:
            field = f"gains.{field}"
        if field in unread:
            raise error(f"{what} {name!r}: {field} is {unread[field]}, so its values change "
                        f"nothing")


def is_concrete(tree) -> bool:
    """True when no leaf of ``tree`` is a JAX tracer (so values can be checked)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def _rk4_stable(z, xp=np):
    return xp.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24) <= 1.0


def _euler_stable(z, xp=np):
    return xp.abs(1 + z) <= 1.0


_STABLE = {"rk4": _rk4_stable, "euler": _euler_stable}


def _real_number(v):
    return (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
            and math.isfinite(float(v)))


def validate_static(sc: Scenario) -> Scenario:
    """Check the static fields (always possible, also under ``jit``/``vmap``); raise
    :class:`ScenarioError` naming the field. Returns ``sc``."""
    if sc.dtype not in DTYPES:
        raise ScenarioError(f"dtype must be one of {DTYPES}, got {sc.dtype!r}")
    if sc.force_mode not in FORCE_MODES:
        raise ScenarioError(f"force_mode must be one of {FORCE_MODES}, got {sc.force_mode!r}")
    if sc.obstacle.kind not in OBSTACLE_KINDS:
        raise ScenarioError(f"obstacle.kind is static: one of {OBSTACLE_KINDS}, "
                            f"got {sc.obstacle.kind!r}")
    if sc.path.kind not in PATH_KINDS:
        raise ScenarioError(f"path.kind is static: one of {PATH_KINDS}, got {sc.path.kind!r}")
    if sc.controller not in CONTROLLERS:
        raise ScenarioError(f"controller must be one of {CONTROLLERS}, got {sc.controller!r}")
    if sc.integrator not in INTEGRATORS:
        raise ScenarioError(f"integrator must be one of {tuple(INTEGRATORS)}, "
                            f"got {sc.integrator!r}")
    if sc.control_update not in CONTROL_UPDATES:
        raise ScenarioError(f"control_update is static: one of {CONTROL_UPDATES} (how a "
                            f"digital controller's states advance over a tick, docs/model.md "
                            f"§11), got {sc.control_update!r}")
    info = np.finfo(sc.dtype)
    for name in ("dt", "duration"):
        v = getattr(sc, name)
        if not _real_number(v):
            raise ScenarioError(f"{name} is static: it must be a finite Python number (s), "
                                f"not {type(v).__name__} {v!r}")
        if v <= 0:
            raise ScenarioError(f"{name} must be a positive finite number (s), got {v!r}")
        if not float(info.tiny) <= v <= float(info.max):
            raise ScenarioError(f"{name}={v!r} s is not a normal {sc.dtype} number, the "
                                f"scenario's dtype (from {float(info.tiny):.4g} to "
                                f"{float(info.max):.4g}): the run would step by 0 or inf")
    steps = sc.duration / sc.dt
    if steps > MAX_STEPS + 0.5:
        raise ScenarioError(f"duration / dt = {sc.duration:g} / {sc.dt:g} = {steps:.4g} steps; "
                            f"a run takes at most {MAX_STEPS} steps (2**31 - 1: the loop's "
                            f"step index is an int32): give a shorter duration or a larger dt")
    if sc.n_steps < 1 or abs(sc.n_steps * sc.dt - sc.duration) > 1e-9 * max(sc.duration, 1):
        raise ScenarioError(f"duration must be a whole number of steps (>= 1) of dt={sc.dt}, "
                            f"got duration={sc.duration}")
    tc = sc.control_period
    if not _real_number(tc) or tc < 0:
        raise ScenarioError(f"control_period is static: a finite Python number >= 0 (s; 0 = "
                            f"continuous), got {tc!r}")
    if tc > 0 and not (_whole(tc, sc.dt) and _whole(sc.duration, tc)):
        raise ScenarioError(f"control_period={tc} s must be a whole multiple of dt={sc.dt} s "
                            f"and divide duration={sc.duration} s")
    if not tc and sc.control_update != CONTROL_UPDATES[0]:
        raise ScenarioError(f"control_update={sc.control_update!r} needs a digital controller "
                            f"(control_period > 0, docs/model.md §11): the continuous loop "
                            f"(control_period = 0) has no controller update form, so it would "
                            f"change nothing; keep control_update={CONTROL_UPDATES[0]!r} or set "
                            f"control_period")
    if not isinstance(sc.hardware, bool):
        raise ScenarioError(f"hardware is static: True or False, got {sc.hardware!r}")
    if sc.pattern is not None:
        m = sc.pattern.m
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
            raise ScenarioError(f"pattern.m is static: an integer >= 1 (points), got {m!r}")
    if is_arm(sc.plant):
        _check_arm(sc)
    fb = sc.frame_buffer
    if isinstance(fb, bool) or not isinstance(fb, (int, np.integer)) or fb < 1:
        raise ScenarioError(f"frame_buffer is static: an integer >= 1 (frames), got {fb!r}")
    if fb > MAX_FRAME_BUFFER:
        raise ScenarioError(f"frame_buffer={fb} frames: at most {MAX_FRAME_BUFFER} (the buffer "
                            f"is unrolled in the compiled program, which grows with it; a "
                            f"latency needs ceil(latency x frame rate) + 1 frames): lower the "
                            f"latency or the frame rate")
    return sc


def _whole(a, b, tol=1e-9):
    """True when ``a`` is a whole multiple (>= 1) of ``b`` (relative tolerance)."""
    k = round(a / b)
    return k >= 1 and abs(k * b - a) <= tol * max(abs(a), abs(b))


def _frames(sc, v, xp):
    """``(ticks per frame, latency in ticks, frames buffered)`` as floats (unrounded)."""
    tc = sc.control_period
    f, lat = v["sensor.frame_rate"], v["sensor.latency"]
    per = xp.where(f > 0, 1.0 / (xp.where(f > 0, f, 1.0) * tc), 1.0)
    lag = lat / tc
    return per, lag, xp.ceil(lag / per - 1e-9) + 1


def _check_timing(sc, v):
    """Frame timing needs a digital controller and whole multiples of its period."""
    f, lat = v["sensor.frame_rate"], v["sensor.latency"]
    if sc.control_period == 0:
        if np.any(f > 0) or np.any(lat > 0):
            raise ScenarioError("sensor.frame_rate and sensor.latency need a digital controller:"
                                " set control_period > 0 (s), a multiple of dt")
        return
    per, lag, need = _frames(sc, v, np)
    if np.any(np.abs(per - np.round(per)) > 1e-6 * per) or np.any(np.round(per) < 1):
        raise ScenarioError(f"1 / sensor.frame_rate must be a whole multiple of control_period="
                            f"{sc.control_period} s, got frame_rate {np.unique(f)} Hz")
    if np.any(np.abs(lag - np.round(lag)) > 1e-6 * np.maximum(lag, 1)):
        raise ScenarioError(f"sensor.latency must be a whole multiple of control_period="
                            f"{sc.control_period} s, got {np.unique(lat)} s")
    if np.any(lat >= sc.duration):
        raise ScenarioError(f"sensor.latency must be shorter than the run (duration="
                            f"{sc.duration:g} s): a frame arrives a latency after it is taken, "
                            f"so with {np.max(lat):g} s the controller would see only the frame "
                            f"of t = 0; give a latency in [0, {sc.duration:g}) s")
    if np.any(need > sc.frame_buffer):
        raise ScenarioError(f"sensor.latency {np.max(lat):g} s spans {int(np.max(need))} frames at "
                            f"the frame rate, more than frame_buffer={sc.frame_buffer}: raise "
                            f"Scenario.frame_buffer (static) or lower the latency")


def _timing_ok(sc, v):
    f, lat = v["sensor.frame_rate"], v["sensor.latency"]
    if sc.control_period == 0:
        return jnp.all(f <= 0) & jnp.all(lat <= 0)
    per, lag, need = _frames(sc, v, jnp)
    return (jnp.all(jnp.abs(per - jnp.round(per)) <= 1e-4 * per) & jnp.all(jnp.round(per) >= 1)
            & jnp.all(jnp.abs(lag - jnp.round(lag)) <= 1e-4 * jnp.maximum(lag, 1))
            & jnp.all(need <= sc.frame_buffer) & jnp.all(lat < sc.duration))


def _shape(sc, name):
    """The shape of one run's leaf ``name`` (:func:`jaxvs.sim.scenario.field_shapes`: the
    pattern's (m, 2) from its static ``m``, a planar arm's leaves from its n)."""
    return field_shapes(sc)[name]


@functools.lru_cache(maxsize=None)
def _raw_key_shape():
    """The shape of a raw key of the default PRNG implementation ((2,) for threefry)."""
    return tuple(jax.eval_shape(lambda: jax.random.key_data(jax.random.key(0))).shape)


def check_key(key, what="key"):
    """Raise :class:`ScenarioError` unless ``key`` is one PRNG key: a typed key of shape ``()``
    (``jax.random.key(seed)``) or a raw key (``jax.random.PRNGKey(seed)``: uint32 of shape
    (2,)); tracers are checked by shape and dtype."""
    dtype = getattr(key, "dtype", None)
    shape = tuple(np.shape(key)) if dtype is not None else None
    if dtype is not None and jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        if shape != ():
            raise ScenarioError(f"{what} must be one PRNG key (shape ()), got a key array of "
                                f"shape {shape}: a batch of runs takes one key each under "
                                f"jax.vmap")
        return key
    want = _raw_key_shape()
    if dtype is None or isinstance(key, (int, float, np.generic)) or np.dtype(dtype) != np.uint32 \
            or shape != want:
        got = (f"{type(key).__name__} {key!r:.60}" if dtype is None or np.ndim(key) == 0
               else f"an array of shape {shape} and dtype {np.dtype(dtype)}")
        raise ScenarioError(f"{what} must be a PRNG key: jax.random.key(seed), or "
                            f"jax.random.PRNGKey(seed) (uint32 of shape {want}), got {got}")
    return key


def check_simulate_args(sc: Scenario, save_every: int, key) -> None:
    """The arguments of :func:`jaxvs.simulate` beside the scenario (static, so also under
    ``jit``/``vmap``): ``save_every`` at most the run's samples (steps, or control ticks with a
    digital controller), ``key`` None or one PRNG key (:func:`check_key`)."""
    digital = bool(sc.control_period)
    n = sc.n_steps // sc.substeps
    if save_every > n:
        unit, per = ("control ticks", "control_period") if digital else ("steps", "dt")
        raise ScenarioError(f"save_every must be at most the number of {unit} of the run "
                            f"(duration / {per} = {n}), got {save_every}")
    if key is not None:
        check_key(key)


def check_unbatched(sc: Scenario) -> Scenario:
    """Raise when a leaf carries a batch axis: one run takes unbatched leaves (use
    ``jax.vmap`` or :mod:`jaxvs.studies` for a batch)."""
    for name, v in _field_values(sc):
        shape = _shape(sc, name)
        if np.ndim(v) > len(shape):
            raise ScenarioError(
                f"{name} has shape {np.shape(v)}, but one run takes shape {shape}: a batch of "
                f"scenarios runs under jax.vmap (or through jaxvs.studies)")
    return sc


def validate(sc: Scenario) -> Scenario:
    """Check a concrete scenario (leaves may carry leading batch axes); raise
    :class:`ScenarioError` naming the first bad field and its valid range. Returns ``sc``."""
    validate_static(sc)
    vals, skip = {}, _unused(sc)
    limit = float(np.finfo(sc.dtype).max)  # a value the run casts to +-inf is refused here
    for name, v in _field_values(sc):
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"{name} must be a real number or array, got {v!r}") from exc
        shape = _shape(sc, name)
        if a.ndim < len(shape) or a.shape[a.ndim - len(shape):] != shape:
            raise ScenarioError(f"{name} must have shape {shape} (plus leading batch axes), "
                                f"got shape {a.shape}")
        finite = np.isfinite(a) | ((a == np.inf) & (name in _MAY_BE_INF))
        if name not in skip and not np.all(finite):
            raise ScenarioError(f"{name} must be finite{' or +inf' if name in _MAY_BE_INF else ''}"
                                f", got {a}")
        big = np.isfinite(a) & (np.abs(a) > limit)
        if name not in skip and np.any(big):
            raise ScenarioError(f"{name} = {np.abs(a[big]).max():g} overflows {sc.dtype}, the "
                                f"scenario's dtype (largest finite value {limit:.4g}): give a "
                                f"smaller value or dtype='float64'")
        vals[name] = a
    if np.any((vals["sensor.quantize"] != 0) & (vals["sensor.quantize"] != 1)):
        raise ScenarioError(f"sensor.quantize must be 0 or 1, got {vals['sensor.quantize']}")
    _check_timing(sc, vals)
    if not sc.hardware:
        for name in _HARDWARE:
            keep = _hardware_default(sc, name)
            if np.any(vals[name] != keep):
                raise ScenarioError(f"{name} needs Scenario.hardware=True (static; the ideal "
                                    f"loop keeps {keep.tolist()}), got "
                                    f"{np.unique(vals[name]).tolist()}")
    for name in _positive(sc):
        if np.any(vals[name] <= 0):
            raise ScenarioError(f"{name} must be > 0, got min {vals[name].min():g}")
    for name in _NONNEGATIVE:
        if np.any(vals[name] < 0):
            raise ScenarioError(f"{name} must be >= 0, got min {vals[name].min():g}")
    for name, what in _directions(sc):
        n = np.hypot(vals[name][..., 0], vals[name][..., 1])
        if np.any(n < MIN_DIRECTION):
            raise ScenarioError(f"{name} ({what}) must be a non-zero vector, |{name}| >= "
                                f"{MIN_DIRECTION:g} (it is normalised), got min length {n.min():g}")
    if sc.obstacle.kind == "wall" and np.any(vals["obstacle.radius"] != 0):
        raise ScenarioError(f"obstacle.radius must be 0 for a wall (obstacle.kind='wall' is the "
                            f"line through obstacle.center), got "
                            f"{np.unique(vals['obstacle.radius']).tolist()}")
    for name in _POS_DEF + _POS_SEMIDEF:
        a = vals[name]
        ev = np.linalg.eigvalsh(0.5 * (a + np.swapaxes(a, -1, -2))).min()
        if (ev <= 0) if name in _POS_DEF else (ev < 0):
            kind = "positive definite" if name in _POS_DEF else "positive semidefinite"
            raise ScenarioError(f"{name} must be {kind} (eigenvalues of its symmetric part "
                                f"{'>' if name in _POS_DEF else '>='} 0), got min eigenvalue "
                                f"{ev:g}")

    # The filters' step (dt, or control_period for a digital controller, whose states step
    # once per tick) must be inside the integrator's stability region for their poles.
    method = _filter_method(sc)
    stable = _STABLE[method]
    h, what = _filter_step(sc)
    for name, poles in _filter_poles(vals, np):
        if not np.all(stable(h * poles)):
            fast = np.abs(poles).max()
            raise ScenarioError(
                f"{what}={h} s is too large for the filter poles of {name} (fastest |pole| "
                f"{fast:.4g} rad/s): {what} * pole must lie in the {method} stability "
                f"region (for real poles {what} < {2.785 if method == 'rk4' else 2.0} / "
                f"|pole|)")

    if is_arm(sc.plant) and arm_n(sc.plant) == 3:
        spread = _pattern_spread(vals["pattern.offsets"], np)
        if np.any(spread <= 0):
            raise ScenarioError("pattern.offsets must not all coincide for a three-link arm: J "
                                "(2m x 3) has full column rank only with distinct points")

    # The image Jacobian must be invertible at the start (Assumption 4.2).
    with jax.ensure_compile_time_eval():  # concrete values, also inside a caller's jit
        det = np.asarray(start_det_rel(sc))
    if is_arm(sc.plant):
        thr = max(1e-3, float(vals["min_det_rel"].max()))
        if not np.all(np.abs(det) >= thr):
            raise ScenarioError(
                f"q0 starts at a singular image Jacobian: the Jacobian measure det_rel "
                f"(docs/model.md §14) is {np.abs(det).min():.3g}; it must be >= max(1e-3, "
                f"min_det_rel) (J is singular at q2 = 0 or ±pi)")
    elif np.any(np.abs(det) < max(1e-3, float(vals["min_det_rel"].max()))):
        raise ScenarioError(
            f"q0 starts at a singular image Jacobian: |det J| / (k_c^2 l1 l2) = "
            f"{np.abs(det).min():.3g}; it must be >= max(1e-3, min_det_rel) "
            f"(J is singular at q2 = 0 or ±pi when the object is centred)")
    return sc


def _filter_step(sc):
    """The step the filters are integrated with, and its field name."""
    return (sc.control_period, "control_period") if sc.control_period else (sc.dt, "dt")


def _filter_method(sc):
    """The method the filters are integrated with: the scenario's integrator in the continuous
    loop, the controller's update form (RK4 or Euler) with a digital controller."""
    if not sc.control_period:
        return sc.integrator
    return "euler" if sc.control_update == "euler" else "rk4"


def _filter_poles(v, xp):
    """``[(name, poles)]`` of the velocity filter and the impedance filter (complex)."""
    return [("gains.b0/gains.b1", velocity_filter_poles(v["gains.b0"], v["gains.b1"], xp)),
            ("gains.Mm/gains.Bb/gains.Kk",
             impedance_poles(v["gains.Mm"], v["gains.Bb"], v["gains.Kk"], xp))]


def _pattern_spread(offsets, xp):
    """``sum_j |d_j - mean d|²`` of a pattern's offsets (..., m, 2)."""
    d = offsets - offsets.mean(-2, keepdims=True)
    return xp.sum(d * d, axis=(-2, -1))


def _arm_start_det_rel(sc: Scenario):
    """The planar arm's Jacobian measure at the start (docs/model.md §14; as the closed loop
    records it: :func:`jaxvs.sim.closed_loop.det_relative`), with the true images of the
    pattern's points (or the object point) and the controller's camera model."""
    from .._pytree import components
    from ..model import arm
    from ..model.features import arm_det_scale, arm_reference_terms
    from ..model.target import position

    q0 = jnp.asarray(sc.q0)
    parts = lambda a: tuple(a[..., i] for i in range(a.shape[-1]))  # noqa: E731
    lengths = parts(jnp.asarray(sc.plant.l))
    tr = arm.arm_trig(parts(q0))
    p = arm.end_effector_terms(lengths, tr)
    s_o = parts(position(sc.path, 0.0))
    offs = (() if sc.pattern is None else
            tuple(parts(jnp.asarray(sc.pattern.offsets)[..., j, :]) for j in range(sc.pattern.m)))
    xis = tuple(arm.project_terms(sc.camera.kc, tr, p, (s_o[0] + d[0], s_o[1] + d[1]))
                for d in (offs or ((0.0, 0.0),)))
    zero = jnp.zeros_like(q0[..., 0])
    z2 = (zero, zero)
    kh = sc.camera_model.kc
    _, _, det = arm_reference_terms(components(jnp.asarray(sc.gains.Lambda), 2), kh, lengths, tr,
                                    tuple(zero for _ in lengths), xis, (z2,) * len(xis), z2,
                                    z2, z2, z2)
    if 2 * len(xis) != len(lengths):
        det = jnp.sqrt(jnp.abs(det))
    return det / arm_det_scale(kh, lengths, offs)


def start_det_rel(sc: Scenario):
    """``det J / (k_c² l1 l2)`` at the initial state (the controller's camera model, the true
    image; leaves may carry batch axes); for a planar arm its own measure
    (:func:`_arm_start_det_rel`)."""
    from ..model.camera import image_jacobian_terms, project
    from ..model.target import position

    if is_arm(sc.plant):
        return _arm_start_det_rel(sc)

    q0 = jnp.asarray(sc.q0)
    xi = project(sc.plant, sc.camera, q0, position(sc.path, 0.0))
    kh, l1, l2 = sc.camera_model.kc, sc.plant.l1, sc.plant.l2
    j11, j12, j21, j22 = image_jacobian_terms(kh, l1, l2, jnp.cos(q0[..., 1]),
                                              jnp.sin(q0[..., 1]), xi[..., 0], xi[..., 1])
    return (j11 * j22 - j12 * j21) / (kh**2 * l1 * l2)


def _definite(a, strict):
    """Whether the symmetric part of ``a`` (..., n, n) is positive definite (``strict``) or
    semidefinite, by an LDL^T factorisation written out in elementwise operations. (A LAPACK
    eigenvalue call here deadlocked XLA's CPU thread pool when a batch was split over several
    host devices.) Tolerances are relative to the largest entry."""
    n = a.shape[-1]
    S = [[0.5 * (a[..., i, j] + a[..., j, i]) for j in range(n)] for i in range(n)]
    tol = 1e-10 * functools.reduce(jnp.maximum, [jnp.abs(S[i][j]) for i in range(n)
                                                 for j in range(n)])
    ok = jnp.asarray(True)
    L, D = [[None] * n for _ in range(n)], [None] * n
    for k in range(n):
        d = S[k][k] - sum((L[k][p] * L[k][p] * D[p] for p in range(k)), 0.0)
        ok &= (d > tol) if strict else (d >= -tol)
        D[k] = d
        zero = d <= tol
        for i in range(k + 1, n):
            r = S[i][k] - sum((L[i][p] * L[k][p] * D[p] for p in range(k)), 0.0)
            ok &= ~zero | (jnp.abs(r) <= tol)  # a zero pivot needs a zero column
            L[i][k] = jnp.where(zero, 0.0, r / jnp.where(zero, 1.0, d))
    return ok


def traced_validity(sc: Scenario):
    """The value checks of :func:`validate` as one traced boolean (True: valid), for use
    under ``jit``/``vmap`` where values cannot raise; inputs are not differentiated."""
    v = jax.tree_util.tree_map(jax.lax.stop_gradient, dict(_field_values(sc)))
    ok = jnp.asarray(True)
    for name, a in v.items():
        if name in _unused(sc):
            continue
        ok &= jnp.all(jnp.isfinite(a) | ((a == jnp.inf) & (name in _MAY_BE_INF)))
    q = v["sensor.quantize"]
    ok &= jnp.all((q == 0) | (q == 1))
    ok &= _timing_ok(sc, v)
    if not sc.hardware:
        for name in _HARDWARE:
            ok &= jnp.all(v[name] == _hardware_default(sc, name))
    for name in _positive(sc):
        ok &= jnp.all(v[name] > 0)
    for name in _NONNEGATIVE:
        ok &= jnp.all(v[name] >= 0)
    for name, _ in _directions(sc):
        ok &= jnp.all(jnp.hypot(v[name][..., 0], v[name][..., 1]) >= MIN_DIRECTION)
    if sc.obstacle.kind == "wall":
        ok &= jnp.all(v["obstacle.radius"] == 0)
    for name in _POS_DEF + _POS_SEMIDEF:
        ok &= jnp.all(_definite(v[name], strict=name in _POS_DEF))
    stable = _STABLE[_filter_method(sc)]
    for _, poles in _filter_poles(v, jnp):
        ok &= jnp.all(stable(_filter_step(sc)[0] * poles, jnp))
    if is_arm(sc.plant) and arm_n(sc.plant) == 3:
        ok &= jnp.all(_pattern_spread(v["pattern.offsets"], jnp) > 0)
    det = jax.lax.stop_gradient(start_det_rel(sc))
    ok &= jnp.abs(det) >= jnp.maximum(1e-3, v["min_det_rel"])
    return ok


