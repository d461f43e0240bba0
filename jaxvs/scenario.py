"""Everything one closed-loop run needs, as one pytree, and its validation (SPEC §1–§8).

Array leaves (vmappable, differentiable): the plant, the true camera and the controller's
camera model, the object path, the obstacle, the gains, ``theta_hat0``, the initial joint
state, the desired image point, the pixel-noise level and the metric settings. Static
(part of the compiled program): ``dt``, ``duration``, ``force_mode``, ``integrator``,
``dtype``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from ._pytree import array_field, pytree_dataclass, static_field
from .camera import Camera
from .controller import Gains
from .dynamics import Plant, theta_components
from .errors import ScenarioError
from .filters import velocity_filter_poles
from .impedance import FORCE_MODES, Obstacle, impedance_poles
from .integrators import INTEGRATORS
from .target import CirclePath

DTYPES = ("float32", "float64")


def _default_theta_hat0():
    # [chosen] all seven parameters 40 % low (the paper: "uncertainties of about 40 %").
    return 0.6 * np.array(theta_components(Plant()), dtype=np.float64)


@pytree_dataclass
class Scenario:
    """One run of the closed loop. Defaults are the paper's Section 6 simulation.

    ``theta_hat0`` (7,) is the controller's initial estimate; it is stored here, not derived
    from ``plant``, so replacing the true plant (a Monte Carlo) keeps the controller's prior.
    ``camera`` is the true camera, ``camera_model`` the one the controller assumes
    (calibration error when they differ). ``pixel_noise`` is the standard deviation (px) of
    white image noise, sampled per step when :func:`jaxvs.simulate` is given a key.
    ``transient`` (s) starts the window of the ``max_err`` metric. A run is flagged diverged
    when ``|q'|`` exceeds ``max_joint_speed`` (rad/s), ``|det J| / (k_c² l1 l2)`` falls below
    ``min_det_rel``, or the state stops being finite.
    """

    plant: Plant = dataclasses.field(default_factory=Plant)
    camera: Camera = dataclasses.field(default_factory=Camera)
    camera_model: Camera = dataclasses.field(default_factory=Camera)
    path: CirclePath = dataclasses.field(default_factory=CirclePath)
    obstacle: Obstacle = dataclasses.field(default_factory=Obstacle)
    gains: Gains = dataclasses.field(default_factory=Gains)
    theta_hat0: object = dataclasses.field(default_factory=_default_theta_hat0)
    q0: object = array_field(np.radians([30.0, 45.0]))
    dq0: object = array_field((0.0, 0.0))
    xi_d: object = array_field((0.0, 0.0))
    pixel_noise: object = 0.0
    transient: object = 2.0
    max_joint_speed: object = 100.0
    min_det_rel: object = 1e-3
    dt: float = static_field(default=1e-3)
    duration: float = static_field(default=20.0)
    force_mode: str = static_field(default="refractory")
    integrator: str = static_field(default="rk4")
    dtype: str = static_field(default="float32")

    @property
    def n_steps(self) -> int:
        """Number of integration steps, ``duration / dt``."""
        return int(round(self.duration / self.dt))


def paper_scenario(**changes) -> Scenario:
    """The Section 6 simulation of the paper (SPEC defaults), optionally with fields changed.

    Values the paper leaves open are SPEC's **[chosen]** ones: object-circle centre
    (0.5, -0.45) m, camera depth 0.5 m, obstacle radius 0 and force stiffness 300,
    ``theta_hat0 = 0.6 theta``, ``dt = 1 ms`` RK4, 20 s.
    """
    sc = Scenario(**changes)
    validate(sc)
    return sc


def _field_values(sc):
    """``(dotted field name, value)`` for every array leaf of the scenario."""
    out = []
    for f in dataclasses.fields(sc):
        if f.metadata.get("static"):
            continue
        v = getattr(sc, f.name)
        if dataclasses.is_dataclass(v):
            out.extend((f"{f.name}.{g.name}", getattr(v, g.name)) for g in dataclasses.fields(v))
        else:
            out.append((f.name, v))
    return out


_SHAPES = {"path.center": (2,), "obstacle.center": (2,), "gains.Lambda": (2, 2),
           "gains.K": (2, 2), "gains.Gamma": (7, 7), "gains.L": (7, 7), "gains.Mm": (2,),
           "gains.Bb": (2,), "gains.Kk": (2,), "theta_hat0": (7,), "q0": (2,), "dq0": (2,),
           "xi_d": (2,)}
_POSITIVE = ("plant.m1", "plant.m2", "plant.lc1", "plant.lc2", "plant.I1", "plant.I2",
             "plant.l1", "plant.l2", "camera.focal", "camera.scale", "camera.depth",
             "camera_model.focal", "camera_model.scale", "camera_model.depth", "obstacle.r",
             "gains.Mm", "gains.Bb", "gains.Kk", "gains.b0", "gains.b1", "max_joint_speed")
_NONNEGATIVE = ("plant.gravity", "plant.payload", "path.radius", "obstacle.radius",
                "obstacle.stiffness", "pixel_noise", "transient", "min_det_rel")
_POS_DEF = ("gains.Lambda", "gains.K", "gains.Gamma")
_POS_SEMIDEF = ("gains.L",)


def is_concrete(tree) -> bool:
    """True when no leaf of ``tree`` is a JAX tracer (so values can be checked)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def _rk4_stable(z):
    return np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24) <= 1.0


def _euler_stable(z):
    return np.abs(1 + z) <= 1.0


def validate(sc: Scenario) -> Scenario:
    """Check a concrete scenario (leaves may carry leading batch axes); raise
    :class:`ScenarioError` naming the first bad field and its valid range. Returns ``sc``."""
    if sc.dtype not in DTYPES:
        raise ScenarioError(f"dtype must be one of {DTYPES}, got {sc.dtype!r}")
    if sc.force_mode not in FORCE_MODES:
        raise ScenarioError(f"force_mode must be one of {FORCE_MODES}, got {sc.force_mode!r}")
    if sc.integrator not in INTEGRATORS:
        raise ScenarioError(f"integrator must be one of {tuple(INTEGRATORS)}, "
                            f"got {sc.integrator!r}")
    for name in ("dt", "duration"):
        v = getattr(sc, name)
        if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ScenarioError(f"{name} must be a positive finite number (s), got {v!r}")
    if sc.n_steps < 1 or abs(sc.n_steps * sc.dt - sc.duration) > 1e-9 * max(sc.duration, 1):
        raise ScenarioError(f"duration must be a whole number of steps dt={sc.dt}, "
                            f"got duration={sc.duration}")

    vals = {}
    for name, v in _field_values(sc):
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ScenarioError(f"{name} must be a real number or array, got {v!r}") from exc
        shape = _SHAPES.get(name, ())
        if a.ndim < len(shape) or a.shape[a.ndim - len(shape):] != shape:
            raise ScenarioError(f"{name} must have shape {shape} (plus leading batch axes), "
                                f"got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ScenarioError(f"{name} must be finite, got {a}")
        vals[name] = a
    for name in _POSITIVE:
        if np.any(vals[name] <= 0):
            raise ScenarioError(f"{name} must be > 0, got min {vals[name].min():g}")
    for name in _NONNEGATIVE:
        if np.any(vals[name] < 0):
            raise ScenarioError(f"{name} must be >= 0, got min {vals[name].min():g}")
    for name in _POS_DEF + _POS_SEMIDEF:
        a = vals[name]
        ev = np.linalg.eigvalsh(0.5 * (a + np.swapaxes(a, -1, -2))).min()
        if (ev <= 0) if name in _POS_DEF else (ev < 0):
            kind = "positive definite" if name in _POS_DEF else "positive semidefinite"
            raise ScenarioError(f"{name} must be {kind} (eigenvalues of its symmetric part "
                                f"{'>' if name in _POS_DEF else '>='} 0), got min eigenvalue {ev:g}")

    # The fixed step must be inside the integrator's stability region for the filter poles.
    stable = _rk4_stable if sc.integrator == "rk4" else _euler_stable
    for name, poles in (("gains.b0/gains.b1", velocity_filter_poles(vals["gains.b0"],
                                                                    vals["gains.b1"])),
                        ("gains.Mm/gains.Bb/gains.Kk",
                         impedance_poles(vals["gains.Mm"], vals["gains.Bb"], vals["gains.Kk"]))):
        if not np.all(stable(sc.dt * poles)):
            fast = np.abs(poles).max()
            raise ScenarioError(
                f"dt={sc.dt} s is too large for the filter poles of {name} (fastest |pole| "
                f"{fast:.4g} rad/s): dt * pole must lie in the {sc.integrator} stability region "
                f"(for real poles dt < {2.785 if sc.integrator == 'rk4' else 2.0} / |pole|)")

    # The image Jacobian must be invertible at the start (Assumption 4.2).
    det = _initial_det_rel(vals)
    if np.any(np.abs(det) < max(1e-3, float(vals["min_det_rel"].max()))):
        raise ScenarioError(
            f"q0 starts at a singular image Jacobian: |det J| / (k_c^2 l1 l2) = "
            f"{np.abs(det).min():.3g}; it must be >= max(1e-3, min_det_rel) "
            f"(J is singular at q2 = 0 or ±pi when the object is centred)")
    return sc


def _initial_det_rel(v):
    """``det J / (k_c² l1 l2)`` at the initial state, in NumPy float64."""
    q1, q2 = v["q0"][..., 0], v["q0"][..., 1]
    l1, l2 = v["plant.l1"], v["plant.l2"]
    kc = v["camera.scale"] * v["camera.focal"] / v["camera.depth"]
    kh = v["camera_model.scale"] * v["camera_model.focal"] / v["camera_model.depth"]
    px = l1 * np.sin(q1) + l2 * np.sin(q1 + q2)
    py = -l1 * np.cos(q1) - l2 * np.cos(q1 + q2)
    a = v["path.phase"]
    ox = v["path.center"][..., 0] + v["path.radius"] * np.cos(a)
    oy = v["path.center"][..., 1] + v["path.radius"] * np.sin(a)
    c, s = np.cos(q1 + q2), np.sin(q1 + q2)
    xi1 = kc * (c * (ox - px) + s * (oy - py))
    xi2 = kc * (-s * (ox - px) + c * (oy - py))
    # det J = k l1 (xi1 c2 - xi2 s2 + k l2 s2) (closed form of camera.image_jacobian_terms)
    det = kh * l1 * (xi1 * np.cos(q2) - xi2 * np.sin(q2) + kh * l2 * np.sin(q2))
    return det / (kh**2 * l1 * l2)


def scenario_to_dict(sc: Scenario) -> dict:
    """A JSON-able record of a scenario (for the files beside results): every array leaf under
    its dotted field name (``"plant.m1"``) as nested lists, and every static field."""
    out = {name: np.asarray(v, np.float64).tolist() for name, v in _field_values(sc)}
    for f in dataclasses.fields(sc):
        if f.metadata.get("static"):
            out[f.name] = getattr(sc, f.name)
    return out
