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

from ..control.interface import Controller
from ..errors import ControllerError, ScenarioError
from ..model.filters import velocity_filter_poles
from ..model.impedance import FORCE_MODES, ForceMode, Shape, impedance_poles
from ..model.robot import Arm
from ..model.target import Path
from . import fields as _fields
from .digital import CONTROL_UPDATES, ControlUpdate
from .integrators import INTEGRATORS, Integrator
from .scenario import (DTYPES, FIELD_DEFAULTS, FIELD_SHAPES, JOINT_FIELDS, Scenario,  # noqa: F401
                       _field_values, field_shapes)

# Effects of real hardware (docs/model.md §11), modelled only when Scenario.hardware is on.
_HARDWARE = ("sensor.quantize", "sensor.image_size", "actuator.tau_max",
             "plant.friction_viscous", "plant.friction_coulomb", "plant.payload_step")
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


def _rules(sc):
    """``[(dotted name, rule, may be +inf)]`` of every leaf with a value rule: the kinds'
    ``RULES`` tables (``"positive"``, ``"nonnegative"``, ``"posdef"``, ``"psd"``,
    ``"direction"``) and ``INFINITE`` (leaves where +inf means unbounded)."""
    out = []
    for name, _, owner, field in _fields.walk(sc):
        rule = getattr(type(owner), "RULES", {}).get(field)
        inf = field in getattr(type(owner), "INFINITE", ())
        out.append((name, rule, inf))
    return out


def _hardware_default(sc, name):
    """The value a hardware leaf keeps in the ideal loop (:data:`FIELD_DEFAULTS`, the paper
    scenario's; at the arm's shape when that differs, e.g. a three-link arm's)."""
    d = FIELD_DEFAULTS[name]
    shape = field_shapes(sc)[name]
    return d if d.shape == shape else np.full(shape, d.flat[0])


def _check_arm(sc):
    """Static checks of the arm (docs/model.md §14): its own (:meth:`Arm.check`: a planar
    arm's link arrays), n = 2 or 3 joints, a pattern of m >= 2 points for three."""
    sc.plant.check("plant")
    n = sc.plant.n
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


def _check_shapes(sc):
    """Every leaf of a kind with a shape table has that shape (plus leading batch axes)."""
    shapes = field_shapes(sc)
    for name, v, owner, _ in _fields.walk(sc):
        if getattr(type(owner), "SHAPES", None) is None:
            continue
        want, got = shapes[name], np.shape(v)
        if len(got) < len(want) or got[len(got) - len(want):] != want:
            extra = ""
            note = getattr(type(sc.plant), "SHAPE_NOTE", None)  # the arm's words for its n
            if note and (name in JOINT_FIELDS or name.startswith("plant.")):
                extra = " for " + note.format(n=sc.plant.n, p=sc.plant.n_params)
            raise ScenarioError(f"{name} must have shape {want} (plus leading batch axes)"
                                f"{extra}, got shape {got}")


def _directions(sc):
    """``[(field, what)]`` of the direction vectors the scenario's kinds use (normalised in
    the loop, so they must not vanish)."""
    return [(name, f"a direction of the {type(owner).__name__}")
            for name, _, owner, field in _fields.walk(sc)
            if getattr(type(owner), "RULES", {}).get(field) == "direction"]


def unread_fields(sc: Scenario) -> dict:
    """``{dotted field name: why}`` of the array leaves whose values the runs of ``sc`` never
    read: its static structure decides (``control_period``, ``hardware``, the pattern,
    ``force_mode``), so a value set there changes nothing. A study axis, a sampled field or a
    tuned gain on one of them is refused (:func:`check_read`). (The kinds carry no leaf they
    do not read: a circle obstacle has no ``normal``, a circle path no ``direction``, the
    IBVS law no ``Gamma``.) A field read only under some condition is listed only where that
    condition does not hold:

    - ``sensor.frame_rate``, ``sensor.latency``: read by a digital controller
      (``control_period > 0``) only;
    - the real-hardware leaves (quantisation, image size, torque limits, friction, the
      payload step and its time ``plant.payload_time``): with ``hardware=True`` only;
    - ``xi_d``: not with a pattern (``pattern.xi_d`` holds every point's desired image);
    - ``obstacle.stiffness``, ``gains.Mm``, ``gains.Bb``, ``gains.Kk``: not with
      ``force_mode='off'`` (no fictitious force: the impedance filter, started at rest, is
      never driven and ``xi_o`` stays 0)."""
    out = {}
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
    if sc.force_mode == ForceMode.OFF:
        out["obstacle.stiffness"] = ("read only by the fictitious force; force_mode='off' "
                                     "applies none")
        for name in ("gains.Mm", "gains.Bb", "gains.Kk"):
            out[name] = ("not read with force_mode='off' (the fictitious force alone drives "
                         "the impedance filter: xi_o stays 0)")
    return out


def check_read(sc: Scenario, names, what, error=ScenarioError):
    """Raise ``error`` when a name of ``names`` (dotted fields, aliases and short gain names,
    entries as ``"plant.m[2]"``: :func:`jaxvs.sim.fields.split`) is a leaf the scenario ``sc``
    does not read (:func:`unread_fields`): ``"{what} 'NAME': FIELD is READ..., so ... changes
    nothing"``."""
    unread = unread_fields(sc)
    for name in names:
        try:
            field = _fields.split(name)[0]
        except ValueError:
            continue  # malformed: the caller's parser names it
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


_KINDS = (("plant", Arm, "an arm: jaxvs.Plant() (the paper's) or jaxvs.PlanarArm(...)"),
          ("path", Path, "a path: jaxvs.CirclePath(...) or jaxvs.LinePath(...)"),
          ("obstacle", Shape, "an obstacle: jaxvs.Obstacle(...) (a circle) or jaxvs.Wall(...)"),
          ("controller", Controller, "a control law: a jaxvs.Controller such as "
                                     "jaxvs.AdaptiveLaw() (docs/guides/custom_controller.md)"))


def validate_static(sc: Scenario) -> Scenario:
    """Check the static fields and the kinds (always possible, also under ``jit``/``vmap``);
    raise :class:`~jaxvs.ScenarioError` naming the field. Returns ``sc``."""
    if sc.dtype not in DTYPES:
        raise ScenarioError(f"dtype must be one of {DTYPES}, got {sc.dtype!r}")
    for name, kind, what in _KINDS:
        v = getattr(sc, name)
        if not isinstance(v, kind):
            raise ScenarioError(f"{name} must be {what}, got {type(v).__name__} {v!r:.80}")
    if not isinstance(sc.force_mode, ForceMode):
        raise ScenarioError(f"force_mode must be one of {FORCE_MODES}, got {sc.force_mode!r}")
    if not isinstance(sc.integrator, Integrator):
        raise ScenarioError(f"integrator must be one of {tuple(INTEGRATORS)}, "
                            f"got {sc.integrator!r}")
    if not isinstance(sc.control_update, ControlUpdate):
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
    if not tc and sc.control_update != ControlUpdate.RK4:
        raise ScenarioError(f"control_update={sc.control_update.value!r} needs a digital "
                            f"controller (control_period > 0, docs/model.md §11): the continuous "
                            f"loop (control_period = 0) has no controller update form, so it "
                            f"would change nothing; keep control_update='rk4' or set "
                            f"control_period")
    if not isinstance(sc.hardware, bool):
        raise ScenarioError(f"hardware is static: True or False, got {sc.hardware!r}")
    if sc.pattern is not None:
        m = sc.pattern.m
        if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
            raise ScenarioError(f"pattern.m is static: an integer >= 1 (points), got {m!r}")
    _check_arm(sc)
    _check_shapes(sc)
    fb = sc.frame_buffer
    if isinstance(fb, bool) or not isinstance(fb, (int, np.integer)) or fb < 1:
        raise ScenarioError(f"frame_buffer is static: an integer >= 1 (frames), got {fb!r}")
    if fb > MAX_FRAME_BUFFER:
        raise ScenarioError(f"frame_buffer={fb} frames: at most {MAX_FRAME_BUFFER} (the buffer "
                            f"is unrolled in the compiled program, which grows with it; a "
                            f"latency needs ceil(latency x frame rate) + 1 frames): lower the "
                            f"latency or the frame rate")
    if sc.controller.discrete and not sc.control_period:
        raise ControllerError(f"{type(sc.controller).__name__} is a discrete-time law "
                              f"(discrete = True): it needs a digital controller, "
                              f"control_period > 0 (s)")
    from .law_checks import check_controller  # the law's shapes, traced once per structure
    check_controller(sc)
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
    """Raise :class:`~jaxvs.ScenarioError` unless ``key`` is one PRNG key: a typed key of
    shape ``()`` (``jax.random.key(seed)``) or a raw key (``jax.random.PRNGKey(seed)``: uint32
    of shape (2,)); tracers are checked by shape and dtype."""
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
    :class:`~jaxvs.ScenarioError` naming the first bad field and its valid range. Returns ``sc``."""
    validate_static(sc)
    vals = {}
    limit = float(np.finfo(sc.dtype).max)  # a value the run casts to +-inf is refused here
    rules = _rules(sc)
    for (name, v), (_, rule, may_inf) in zip(_field_values(sc), rules):
        try:
            raw = np.asarray(v)
        except (TypeError, ValueError):  # a ragged sequence
            raw = np.asarray(None)
        if raw.dtype.kind not in "biuf":  # a string ("0.03") is not a number, nor an object
            raise ScenarioError(f"{name} must be a real number or array, got {v!r:.80}")
        a = raw.astype(np.float64)
        finite = np.isfinite(a) | ((a == np.inf) & may_inf)
        if not np.all(finite):
            raise ScenarioError(f"{name} must be finite{' or +inf' if may_inf else ''}"
                                f", got {a}")
        big = np.isfinite(a) & (np.abs(a) > limit)
        if np.any(big):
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
    for name, rule, _ in rules:
        a = vals[name]
        if rule == "positive" and np.any(a <= 0):
            raise ScenarioError(f"{name} must be > 0, got min {a.min():g}")
        if rule == "nonnegative" and np.any(a < 0):
            raise ScenarioError(f"{name} must be >= 0, got min {a.min():g}")
        if rule == "direction":
            n = np.hypot(a[..., 0], a[..., 1])
            if np.any(n < MIN_DIRECTION):
                raise ScenarioError(f"{name} (a direction, normalised in the loop) must be a "
                                    f"non-zero vector, |{name}| >= {MIN_DIRECTION:g}, got min "
                                    f"length {n.min():g}")
        if rule in ("posdef", "psd"):
            ev = np.linalg.eigvalsh(0.5 * (a + np.swapaxes(a, -1, -2))).min()
            strict = rule == "posdef"
            if (ev <= 0) if strict else (ev < 0):
                kind = "positive definite" if strict else "positive semidefinite"
                raise ScenarioError(f"{name} must be {kind} (eigenvalues of its symmetric "
                                    f"part {'>' if strict else '>='} 0), got min eigenvalue "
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

    if sc.plant.n > 2:  # J (2m x n) needs distinct points for full column rank
        spread = _pattern_spread(vals["pattern.offsets"], np)
        if np.any(spread <= 0):
            raise ScenarioError("pattern.offsets must not all coincide for a three-link arm: J "
                                "(2m x 3) has full column rank only with distinct points")

    # The image Jacobian must be invertible at the start (Assumption 4.2).
    with jax.ensure_compile_time_eval():  # concrete values, also inside a caller's jit
        det = np.asarray(start_det_rel(sc))
    if np.any(np.abs(det) < max(1e-3, float(vals["min_det_rel"].max()))):
        raise ScenarioError(
            f"q0 starts at a singular image Jacobian: the Jacobian measure det_rel "
            f"(|det J| / (k_c^2 l1 l2) for the paper's arm, docs/model.md §3, §14) is "
            f"{np.abs(det).min():.3g}; it must be >= max(1e-3, min_det_rel) (J is singular at "
            f"q2 = 0 or ±pi when the object is centred)")
    return sc


def _filter_step(sc):
    """The step the filters are integrated with, and its field name."""
    return (sc.control_period, "control_period") if sc.control_period else (sc.dt, "dt")


def _filter_method(sc):
    """The method the filters are integrated with: the scenario's integrator in the continuous
    loop, the controller's update form (RK4 or Euler) with a digital controller."""
    if not sc.control_period:
        return Integrator(sc.integrator).value
    return ControlUpdate(sc.control_update).filter_method


def _filter_poles(v, xp):
    """``[(name, poles)]`` of the velocity filter and the impedance filter (complex)."""
    return [("gains.b0/gains.b1", velocity_filter_poles(v["gains.b0"], v["gains.b1"], xp)),
            ("gains.Mm/gains.Bb/gains.Kk",
             impedance_poles(v["gains.Mm"], v["gains.Bb"], v["gains.Kk"], xp))]


def _pattern_spread(offsets, xp):
    """``sum_j |d_j - mean d|²`` of a pattern's offsets (..., m, 2)."""
    d = offsets - offsets.mean(-2, keepdims=True)
    return xp.sum(d * d, axis=(-2, -1))


def start_det_rel(sc: Scenario):
    """The Jacobian measure ``det_rel`` at the initial state (docs/model.md §8.5, §14: as the
    closed loop records it), with the true images of the pattern's points (or the object
    point) and the controller's camera model; leaves may carry batch axes. For the paper's
    arm and one point, ``det J / (k_c² l1 l2)``."""
    from .._pytree import pairs
    from ..model.features import arm_det_scale

    arm = sc.plant.model()
    q0 = jnp.asarray(sc.q0)
    tr = arm.trig(pairs(q0))
    p = arm.tip(tr)
    s_o = pairs(sc.path.position(0.0))
    offs = (() if sc.pattern is None else
            tuple(pairs(jnp.asarray(sc.pattern.offsets)[..., j, :]) for j in range(sc.pattern.m)))
    xis = tuple(arm.project(sc.camera.kc, tr, p, (s_o[0] + d[0], s_o[1] + d[1]))
                for d in (offs or ((0.0, 0.0),)))
    kh = sc.camera_model.kc
    if hasattr(arm, "det_scale"):
        arm = arm.replace(det_scale=arm_det_scale(kh, arm.l, offs))
    return arm.det_relative(arm.jacobian_det(kh, tr, xis), kh)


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
    rules = _rules(sc)
    ok = jnp.asarray(True)
    for name, _, may_inf in rules:
        a = v[name]
        ok &= jnp.all(jnp.isfinite(a) | ((a == jnp.inf) & may_inf))
    q = v["sensor.quantize"]
    ok &= jnp.all((q == 0) | (q == 1))
    ok &= _timing_ok(sc, v)
    if not sc.hardware:
        for name in _HARDWARE:
            ok &= jnp.all(v[name] == _hardware_default(sc, name))
    for name, rule, _ in rules:
        a = v[name]
        if rule == "positive":
            ok &= jnp.all(a > 0)
        elif rule == "nonnegative":
            ok &= jnp.all(a >= 0)
        elif rule == "direction":
            ok &= jnp.all(jnp.hypot(a[..., 0], a[..., 1]) >= MIN_DIRECTION)
        elif rule in ("posdef", "psd"):
            ok &= jnp.all(_definite(a, strict=rule == "posdef"))
    stable = _STABLE[_filter_method(sc)]
    for _, poles in _filter_poles(v, jnp):
        ok &= jnp.all(stable(_filter_step(sc)[0] * poles, jnp))
    if sc.plant.n > 2:
        ok &= jnp.all(_pattern_spread(v["pattern.offsets"], jnp) > 0)
    det = jax.lax.stop_gradient(start_det_rel(sc))
    ok &= jnp.abs(det) >= jnp.maximum(1e-3, v["min_det_rel"])
    return ok
