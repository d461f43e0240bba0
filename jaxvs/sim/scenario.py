"""Everything one closed-loop run needs, as one pytree, and its validation (docs/model.md).

Array leaves (vmappable, differentiable): the plant, the true camera and the controller's
camera model, the object path, the obstacle, the control law's gains, the filters' gains, the
initial joint state, the desired image point, the sensor and actuator, and the metric
settings. Static (part of the compiled program): ``dt``, ``duration``, ``force_mode``,
``integrator``, ``control_period``, ``control_update``, ``dtype``, and the kinds: the plant's
(the paper's :class:`~jaxvs.Plant` or a planar n-link :class:`~jaxvs.PlanarArm`, n = 2 or 3,
docs/model.md §14, and its n), the path's, the obstacle's and the law's classes. The shapes of
the joint-sized leaves follow n (:func:`field_shapes`).
"""

from __future__ import annotations
from jax.typing import ArrayLike

import dataclasses
import math

import numpy as np

from .._pytree import array_field, pytree_dataclass, static_field
from ..control.interface import Controller
from ..control.paper import AdaptiveLaw
from ..model.actuator import Actuator
from ..model.planar.params import PlanarArm, theta_from_arm
from ..model.planar.params import is_arm as is_arm  # noqa: F401 (kept for callers outside the loop)
from ..model.camera import Camera
from ..model.controller import Gains
from ..model.dynamics import Plant
from ..errors import ScenarioError  # noqa: F401 (re-exported)
from ..model.features import Pattern, centred_pattern
from ..model.impedance import ForceMode, Obstacle, Shape, Wall
from ..model.robot import Arm
from ..model.sensor import Sensor
from ..model.target import CirclePath, Path, line_path
from . import fields as _fields
from .digital import ControlUpdate
from .integrators import Integrator

DTYPES = ("float32", "float64")

# Static options given by their string values are turned into their kinds (command lines and
# saved configs give strings).
_OPTIONS = {"force_mode": ForceMode, "integrator": Integrator, "control_update": ControlUpdate}


@pytree_dataclass
class Scenario:
    """One run of the closed loop. Defaults are the paper's Section 6 simulation.

    ``plant`` is the true plant, an :class:`~jaxvs.model.robot.Arm`: the paper's
    :class:`~jaxvs.Plant` (7 parameters) or a :class:`~jaxvs.PlanarArm` of n = 2 or 3 links
    (3n parameters; docs/model.md §14, e.g. :func:`three_link_scenario`); ``q0``, ``dq0``,
    ``actuator.tau_max`` then have n entries. ``controller`` is the control law, a
    :class:`~jaxvs.Controller` (default the paper's :class:`~jaxvs.AdaptiveLaw`, whose ``K``
    is n × n, ``Gamma``, ``L`` p × p and ``theta_hat0`` (p,) the initial estimate; any law of
    your own, docs/guides/custom_controller.md). ``gains`` are the filters' gains (impedance
    ``Mm``, ``Bb``, ``Kk``, velocity filter ``b0``, ``b1``). ``camera`` is the true camera,
    ``camera_model`` the one the controller assumes (calibration error when they differ).
    ``path`` the object's path (:class:`~jaxvs.CirclePath`, :class:`~jaxvs.LinePath`),
    ``obstacle`` the obstacle (:class:`~jaxvs.Obstacle`, a circle, or :class:`~jaxvs.Wall`).
    ``sensor`` (:class:`~jaxvs.model.sensor.Sensor`): frame rate, latency, pixel noise (px
    std; per step in the continuous loop, per frame in sampled mode, drawn when
    :func:`jaxvs.simulate` is given a key), quantisation, field of view; ``actuator``
    (:class:`~jaxvs.model.actuator.Actuator`): torque limits. ``control_period`` (static, s; 0
    = the paper's continuous loop): a digital controller ticking every ``control_period`` with
    a zero-order hold (docs/model.md §11); ``control_update`` (static, a
    :class:`~jaxvs.ControlUpdate` or its string): how its states advance over a tick,
    ``"rk4"`` (the law re-evaluated at every RK4 stage), ``"rk4_held"`` (the law's input held
    at its tick value) or ``"euler"`` (one forward-Euler step); ``frame_buffer`` (static):
    frames the latency buffer holds. ``pattern`` (:class:`~jaxvs.model.features.Pattern`,
    default None: the paper's single point): ``m`` feature points and the least-squares law
    of docs/model.md §10. ``hardware`` (static): model image quantisation and field of view,
    torque limits, friction and the payload step (off: the paper's ideal loop, and those
    fields must keep their defaults). ``force_mode`` (a :class:`~jaxvs.ForceMode` or its
    string), ``integrator`` (a :class:`~jaxvs.Integrator` or its string). ``transient`` (s)
    starts the window of the ``max_err`` metric. A run is flagged diverged when ``|q'|``
    exceeds ``max_joint_speed`` (rad/s), ``|det J| / (k_c² l1 l2)`` falls below
    ``min_det_rel``, or the state stops being finite.
    """

    plant: Arm = dataclasses.field(default_factory=Plant)
    camera: Camera = dataclasses.field(default_factory=Camera)
    camera_model: Camera = dataclasses.field(default_factory=Camera)
    path: Path = dataclasses.field(default_factory=CirclePath)
    obstacle: Shape = dataclasses.field(default_factory=Obstacle)
    controller: Controller = dataclasses.field(default_factory=AdaptiveLaw)
    gains: Gains = dataclasses.field(default_factory=Gains)
    q0: ArrayLike = array_field(np.radians([30.0, 45.0]))
    dq0: ArrayLike = array_field((0.0, 0.0))
    xi_d: ArrayLike = array_field((0.0, 0.0))
    pattern: Pattern | None = None
    sensor: Sensor = dataclasses.field(default_factory=Sensor)
    actuator: Actuator = dataclasses.field(default_factory=Actuator)
    transient: ArrayLike = 2.0
    max_joint_speed: ArrayLike = 100.0
    min_det_rel: ArrayLike = 1e-3
    dt: float = static_field(default=1e-3)
    duration: float = static_field(default=20.0)
    force_mode: ForceMode = static_field(default=ForceMode.REFRACTORY)
    integrator: Integrator = static_field(default=Integrator.RK4)
    dtype: str = static_field(default="float32")
    control_period: float = static_field(default=0.0)
    control_update: ControlUpdate = static_field(default=ControlUpdate.RK4)
    frame_buffer: int = static_field(default=4)
    hardware: bool = static_field(default=False)

    SHAPES = {"q0": ("n",), "dq0": ("n",), "xi_d": (2,)}  # one run's shapes; the rest scalars
    RULES = {"max_joint_speed": "positive", "transient": "nonnegative",
             "min_det_rel": "nonnegative"}

    def __post_init__(self):
        for name, kind in _OPTIONS.items():
            v = getattr(self, name)
            if not isinstance(v, kind) and isinstance(v, str):
                try:
                    object.__setattr__(self, name, kind(v))
                except ValueError:
                    raise ScenarioError(
                        f"{name} must be one of {tuple(k.value for k in kind)} (a "
                        f"jaxvs.{kind.__name__}), got {v!r}") from None

    @property
    def n_steps(self) -> int:
        """Number of integration steps, ``duration / dt``."""
        return int(round(self.duration / self.dt))

    @property
    def substeps(self) -> int:
        """Plant steps per control tick (``control_period / dt``; 1 when continuous)."""
        return int(round(self.control_period / self.dt)) if self.control_period else 1


def check_changes(changes, preset="paper_scenario"):
    """Raise :class:`~jaxvs.ScenarioError` when a keyword of ``changes`` (a preset's ``**changes``)
    is not a field of :class:`Scenario`, naming it and listing the fields."""
    names = [f.name for f in dataclasses.fields(Scenario)]
    bad = [k for k in changes if k not in names]
    if bad:
        verb = "is not a field" if len(bad) == 1 else "are not fields"
        raise ScenarioError(
            f"{preset}: {', '.join(map(repr, bad))} {verb} of jaxvs.Scenario; its fields are "
            f"{', '.join(names)} (a group's own fields through the group, e.g. "
            f"sensor=Sensor(latency=0.02) or plant=sc.plant.replace(m1=25.0))")


def paper_scenario(**changes) -> Scenario:
    """The Section 6 simulation of the paper (docs/model.md defaults), optionally with fields
    changed.

    Values the paper leaves open are the **[chosen]** ones of docs/model.md: object-circle centre
    (0.5, -0.45) m, camera depth 0.5 m, obstacle radius 0 and force stiffness 300,
    ``theta_hat0 = 0.6 theta``, ``dt = 1 ms`` RK4, 20 s.
    """
    check_changes(changes, "paper_scenario")
    sc = Scenario(**changes)
    validate(sc)
    return sc


def contour_scenario(**changes) -> Scenario:
    """Contour tracking with the attractive force (the paper's second use case, docs/model.md
    §5): a circular obstacle of radius 0.12 m at the centre of the object's circle (radius
    0.2 m), so the object moves 8 cm from the surface while the attractive force pulls the end
    effector to the activation distance r = 0.1 m everywhere: the impedance filter then holds
    it near the contour, not on the object (equilibrium a' = a + (r - a) k / (k + K_k) = 9.8 cm
    from the surface). The arm starts on the contour (distance r from the surface, where the
    force is zero) next to the object's start point, elbow up. Every other value as
    :func:`paper_scenario`."""
    check_changes(changes, "contour_scenario")
    base = Scenario()
    start = np.asarray(base.path.center) + [0.12 + float(base.obstacle.r), 0.0]
    sc = base.replace(force_mode="attractive", q0=_inverse_kinematics(base.plant, start),
                      obstacle=base.obstacle.replace(center=np.asarray(base.path.center,
                                                                       np.float64).copy(),
                                                     radius=0.12))
    sc = sc.replace(**changes)
    validate(sc)
    return sc


def wall_scenario(**changes) -> Scenario:
    """Contour tracking along a straight wall with the attractive force (docs/model.md §5)
    **[chosen]**: the object moves back and forth along the horizontal line y = -0.45 m,
    ``s_o(t) = (0.5 + 0.2 sin(1.05 t), -0.45)`` m (the default circle's centre, radius and
    speed as the stroke's centre, amplitude and angular rate), and the wall is the line
    y = -0.53 m with its normal (0, 1) pointing up to the free side, so the object moves 8 cm
    from the surface, as in :func:`contour_scenario`. The attractive force pulls the end
    effector to r = 0.1 m and the impedance filter holds it near the contour, at the
    equilibrium a' = a + (r - a) k / (k + K_k) = 9.82 cm from the wall. The arm starts on the
    contour (distance r from the wall, force zero) 2 cm above the object's start point,
    elbow up. Every other value as :func:`paper_scenario`."""
    check_changes(changes, "wall_scenario")
    base = Scenario()
    c, u, n = np.asarray(base.path.center, np.float64), (1.0, 0.0), np.array([0.0, 1.0])
    gap = 0.08  # m, object to wall
    wall = c - gap * n
    start = wall + float(base.obstacle.r) * n
    sc = base.replace(force_mode="attractive", q0=_inverse_kinematics(base.plant, start),
                      path=line_path(c, u, base.path.radius, base.path.omega,
                                     base.path.phase),
                      obstacle=Wall(center=wall, normal=n, r=base.obstacle.r,
                                    stiffness=base.obstacle.stiffness))
    sc = sc.replace(**changes)
    validate(sc)
    return sc


# [chosen] three-link preset (docs/model.md §14): the camera centred on s_o(0) at a camera
# angle of 8.50°, q2 as far from 0 and pi as possible round the whole circle.
THREE_LINK_Q0 = (0.808253, 0.930899, -1.590799)
THREE_LINK_OFFSETS = ((0.05, 0.0), (-0.05, 0.0))  # m: two points 0.1 m apart


def three_link_scenario(**changes) -> Scenario:
    """The **[chosen]** three-link preset of docs/model.md §14: a :class:`~jaxvs.PlanarArm`
    with ``l = (0.45, 0.35, 0.20)`` m (the paper's reach of 1 m), ``m = (23.9, 6.0, 2.5)`` kg
    (link 3 carries the camera), ``lc = (0.091, 0.15, 0.08)`` m, ``I = (1.27, 0.30, 0.04)``
    kg m²; the paper's path, obstacle, camera and filters; ``Lambda = 15 I`` (on each point's
    error), ``K = 100 I3``, ``Gamma = 0.9 I9``, ``L = 0.00025 I9``, ``theta_hat0 = 0.6
    theta``; ``q0 = (0.808253, 0.930899, -1.590799)`` rad; two feature points at ``(±0.05,
    0)`` m from the object with the desired images of docs/model.md §10 (the pattern seen with
    the camera centred on ``s_o`` at the initial camera angle, 8.50°). ``changes`` replace
    top-level fields afterwards (the pattern keeps the preset's desired images)."""
    check_changes(changes, "three_link_scenario")
    plant = PlanarArm()
    theta = np.asarray(theta_from_arm(plant), np.float64)
    base = Scenario(plant=plant, q0=np.array(THREE_LINK_Q0), dq0=np.zeros(3),
                    controller=AdaptiveLaw(K=100.0 * np.eye(3), Gamma=0.9 * np.eye(9),
                                           L=0.00025 * np.eye(9), theta_hat0=0.6 * theta),
                    actuator=Actuator(tau_max=np.full(3, np.inf)))
    sc = base.replace(pattern=centred_pattern(base, THREE_LINK_OFFSETS)).replace(**changes)
    validate(sc)
    return sc


def _inverse_kinematics(plant, p):
    """Joint angles (rad, q2 > 0) that put the end effector at ``p`` (m), float64."""
    l1, l2 = float(plant.l1), float(plant.l2)
    r2 = float(p[0] ** 2 + p[1] ** 2)
    q2 = math.acos((r2 - l1 * l1 - l2 * l2) / (2 * l1 * l2))
    q1 = math.atan2(p[0], -p[1]) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
    return np.array([q1, q2])


def realistic_scenario(**changes) -> Scenario:
    """The paper scenario on real hardware, the **[chosen]** preset of docs/model.md §11: a
    1 kHz digital controller (``control_period = 1 ms``), a 50 Hz camera with 20 ms latency,
    0.5 px noise, quantised to whole pixels, 640 × 480 px, torque limits (250, 100) N m,
    joint friction ``F_v = (0.5, 0.2)`` N m s/rad, ``F_c = (1.0, 0.5)`` N m; every other value
    as :func:`paper_scenario`. ``changes`` replace top-level fields afterwards."""
    check_changes(changes, "realistic_scenario")
    base = Scenario()
    sc = base.replace(
        control_period=1e-3, hardware=True,
        sensor=Sensor(frame_rate=50.0, latency=0.02, pixel_noise=0.5, quantize=1.0,
                      image_size=np.array([640.0, 480.0])),
        actuator=Actuator(tau_max=np.array([250.0, 100.0])),
        plant=base.plant.replace(friction_viscous=np.array([0.5, 0.2]),
                                 friction_coulomb=np.array([1.0, 0.5])))
    sc = sc.replace(**changes)
    validate(sc)
    return sc


def _field_values(sc):
    """``(dotted field name, value)`` for every array leaf of the scenario
    (:func:`jaxvs.sim.fields.leaves`)."""
    return _fields.leaves(sc)


# The shape of every array leaf of the paper scenario, read off the defaults.
FIELD_DEFAULTS = {name: np.asarray(v, np.float64) for name, v in _field_values(Scenario())}
FIELD_SHAPES = _fields.shapes(Scenario())

# Leaves whose shape follows the arm (docs/model.md §14): "n" joints, "p" = 3n parameters.
JOINT_FIELDS = {"q0": ("n",), "dq0": ("n",), "controller.theta_hat0": ("p",),
                "controller.K": ("n", "n"), "controller.Gamma": ("p", "p"),
                "controller.L": ("p", "p"), "actuator.tau_max": ("n",)}
ARM_LINK_FIELDS = ("l", "m", "lc", "I", "friction_viscous", "friction_coulomb")  # (n,) each


def field_shapes(sc: Scenario) -> dict:
    """``{dotted name: shape}`` of one run's array leaves for the scenario ``sc`` (static: read
    from its kinds' shape tables, n, p = 3n and its pattern's ``m``), in field order
    (:func:`jaxvs.sim.fields.shapes`). Every leaf is addressable by its dotted name and index
    (``plant.m[2]``, ``controller.K[1]``)."""
    return _fields.shapes(sc)


def scenario_to_dict(sc: Scenario) -> dict:
    """A JSON-able record of a scenario (for the files beside results): every array leaf under
    its dotted field name (``"plant.m1"``, ``"controller.K"``) as nested lists, every static
    field (its string value; those of a group under their dotted name) and the kinds
    (``"path.kind"``, ``"obstacle.kind"``: ``"circle"``, ``"line"``, ``"wall"``;
    ``"controller.kind"``: the law's class)."""
    out = {name: np.asarray(v, np.float64).tolist() for name, v in _field_values(sc)}
    for f in dataclasses.fields(sc):
        v = getattr(sc, f.name)
        if f.metadata.get("static"):
            out[f.name] = v.value if isinstance(v, (ForceMode, Integrator, ControlUpdate)) else v
        elif dataclasses.is_dataclass(v):
            out.update((f"{f.name}.{g.name}", getattr(v, g.name))
                       for g in dataclasses.fields(v) if g.metadata.get("static"))
    for name in ("path", "obstacle"):
        out[f"{name}.kind"] = type(getattr(sc, name)).KIND
    law = type(sc.controller)
    out["controller.kind"] = f"{law.__module__}.{law.__qualname__}"
    return out


# Validation lives in jaxvs.sim.validation; the names stay importable from here.
from .validation import (check_unbatched, is_concrete, start_det_rel,  # noqa: E402,F401
                         traced_validity, validate, validate_static)
