"""Everything one closed-loop run needs, as one pytree, and its validation (docs/model.md).

Array leaves (vmappable, differentiable): the plant, the true camera and the controller's
camera model, the object path, the obstacle, the gains, ``theta_hat0``, the initial joint
state, the desired image point, the pixel-noise level and the metric settings. Static
(part of the compiled program): ``dt``, ``duration``, ``force_mode``, ``integrator``,
``controller``, ``dtype``, and the shapes ``obstacle.kind`` (circle or wall) and ``path.kind``
(circle or line). The plant is the paper's :class:`~jaxvs.Plant` or a planar n-link arm
(:class:`~jaxvs.PlanarArm`, n = 2 or 3, docs/model.md §14); its kind and n are static, and
the shapes of the joint-sized leaves follow n (:func:`field_shapes`).
"""

from __future__ import annotations
from jax.typing import ArrayLike

import dataclasses
import math

import numpy as np

from .._pytree import array_field, pytree_dataclass, static_field
from ..model.actuator import Actuator
from ..model.arm import PlanarArm, arm_n, theta_from_arm
from ..model.camera import Camera
from ..model.controller import Gains
from ..model.dynamics import Plant, theta_components
from ..errors import ScenarioError  # noqa: F401 (re-exported)
from ..model.features import Pattern, centred_pattern
from ..model.impedance import Obstacle
from ..model.sensor import Sensor
from ..model.target import CirclePath, line_path

DTYPES = ("float32", "float64")


def _default_theta_hat0():
    # [chosen] all seven parameters 40 % low (the paper: "uncertainties of about 40 %").
    return 0.6 * np.array(theta_components(Plant()), dtype=np.float64)


@pytree_dataclass
class Scenario:
    """One run of the closed loop. Defaults are the paper's Section 6 simulation.

    ``plant`` is the true plant: the paper's :class:`~jaxvs.Plant` (7 parameters) or a
    :class:`~jaxvs.PlanarArm` of n = 2 or 3 links (3n parameters; docs/model.md §14, e.g.
    :func:`three_link_scenario`); ``q0``, ``dq0``, ``actuator.tau_max`` then have n entries,
    ``gains.K`` is n × n, ``gains.Gamma``, ``gains.L`` 3n × 3n and ``theta_hat0`` 3n
    (:func:`field_shapes`). ``theta_hat0`` (7,) is the controller's initial estimate; it is
    stored here, not derived from ``plant``, so replacing the true plant (a Monte Carlo) keeps
    the controller's prior.
    ``camera`` is the true camera, ``camera_model`` the one the controller assumes
    (calibration error when they differ). ``sensor`` (:class:`~jaxvs.model.sensor.Sensor`): frame
    rate, latency, pixel noise (px std; per step in the continuous loop, per frame in sampled
    mode, drawn when :func:`jaxvs.simulate` is given a key), quantisation, field of view;
    ``actuator`` (:class:`~jaxvs.model.actuator.Actuator`): torque limits. ``control_period``
    (static, s; 0 = the paper's continuous loop): a digital controller ticking every
    ``control_period`` with a zero-order hold (docs/model.md §11); ``control_update``
    (static): how its states advance over a tick, ``"rk4"`` (the law re-evaluated at every
    RK4 stage), ``"rk4_held"`` (the adaptation input held at its tick value) or ``"euler"``
    (one forward-Euler step), docs/model.md §11; ``frame_buffer`` (static):
    frames the latency buffer holds. ``pattern`` (:class:`~jaxvs.model.features.Pattern`, default
    None: the paper's single point): ``m`` feature points and the least-squares law of
    docs/model.md §10. ``hardware`` (static): model image quantisation and field
    of view, torque limits, friction and the payload step (off: the paper's ideal loop, and
    those fields must keep their defaults). ``controller`` (static): ``"adaptive"`` or ``"ibvs"``.
    ``transient`` (s) starts the window of the ``max_err`` metric. A run is flagged diverged
    when ``|q'|`` exceeds ``max_joint_speed`` (rad/s), ``|det J| / (k_c² l1 l2)`` falls below
    ``min_det_rel``, or the state stops being finite.
    """

    plant: Plant | PlanarArm = dataclasses.field(default_factory=Plant)
    camera: Camera = dataclasses.field(default_factory=Camera)
    camera_model: Camera = dataclasses.field(default_factory=Camera)
    path: CirclePath = dataclasses.field(default_factory=CirclePath)
    obstacle: Obstacle = dataclasses.field(default_factory=Obstacle)
    gains: Gains = dataclasses.field(default_factory=Gains)
    theta_hat0: ArrayLike = dataclasses.field(default_factory=_default_theta_hat0)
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
    force_mode: str = static_field(default="refractory")
    integrator: str = static_field(default="rk4")
    dtype: str = static_field(default="float32")
    controller: str = static_field(default="adaptive")
    control_period: float = static_field(default=0.0)
    control_update: str = static_field(default="rk4")
    frame_buffer: int = static_field(default=4)
    hardware: bool = static_field(default=False)

    @property
    def n_steps(self) -> int:
        """Number of integration steps, ``duration / dt``."""
        return int(round(self.duration / self.dt))

    @property
    def substeps(self) -> int:
        """Plant steps per control tick (``control_period / dt``; 1 when continuous)."""
        return int(round(self.control_period / self.dt)) if self.control_period else 1


def check_changes(changes, preset="paper_scenario"):
    """Raise :class:`ScenarioError` when a keyword of ``changes`` (a preset's ``**changes``)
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
                      obstacle=base.obstacle.replace(kind="wall", center=wall, normal=n))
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
                    theta_hat0=0.6 * theta,
                    gains=Gains(K=100.0 * np.eye(3), Gamma=0.9 * np.eye(9),
                                L=0.00025 * np.eye(9)),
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
    """``(dotted field name, value)`` for every array leaf of the scenario."""
    out = []
    for f in dataclasses.fields(sc):
        if f.metadata.get("static"):
            continue
        v = getattr(sc, f.name)
        if v is None:  # an optional group that is absent (pattern)
            continue
        if dataclasses.is_dataclass(v):
            out.extend((f"{f.name}.{g.name}", getattr(v, g.name)) for g in dataclasses.fields(v)
                       if not g.metadata.get("static"))
        else:
            out.append((f.name, v))
    return out


# The shape of every array leaf, read off the defaults (one table: gains, centres, q0, ...).
FIELD_DEFAULTS = {name: np.asarray(v, np.float64) for name, v in _field_values(Scenario())}
FIELD_SHAPES = {name: v.shape for name, v in FIELD_DEFAULTS.items()}

# Leaves whose shape follows the arm (docs/model.md §14): "n" joints, "p" = 3n parameters.
JOINT_FIELDS = {"q0": ("n",), "dq0": ("n",), "theta_hat0": ("p",), "gains.K": ("n", "n"),
                "gains.Gamma": ("p", "p"), "gains.L": ("p", "p"), "actuator.tau_max": ("n",)}
ARM_LINK_FIELDS = ("l", "m", "lc", "I", "friction_viscous", "friction_coulomb")  # (n,) each


def is_arm(plant) -> bool:
    """True for a :class:`~jaxvs.PlanarArm` (docs/model.md §14), False for the paper's
    :class:`~jaxvs.Plant` (static: the plant kind is part of the program)."""
    return isinstance(plant, PlanarArm)


def field_shapes(sc: Scenario) -> dict:
    """``{dotted name: shape}`` of one run's array leaves for the scenario ``sc`` (static: read
    from its plant kind, ``n`` and its pattern's ``m``), in field order. The paper's arm gives
    :data:`FIELD_SHAPES` (plus ``pattern.offsets``, ``pattern.xi_d`` (m, 2) with a pattern); a
    planar arm of n links has its own ``plant.*`` leaves (``plant.l``, ``plant.m``,
    ``plant.lc``, ``plant.I`` and the friction (n,), the rest scalars) and the leaves of
    :data:`JOINT_FIELDS` sized by n (``p = 3n``). Every leaf is addressable by its dotted name
    and index (``plant.m[2]``, ``gains.K[1]``)."""
    if is_arm(sc.plant):
        n = arm_n(sc.plant)
        size = {"n": n, "p": 3 * n}
    out = {}
    for name, _ in _field_values(sc):
        if name.startswith("pattern."):
            out[name] = (sc.pattern.m, 2)
        elif not is_arm(sc.plant):
            out[name] = FIELD_SHAPES[name]
        elif name.startswith("plant."):
            out[name] = (n,) if name[len("plant."):] in ARM_LINK_FIELDS else ()
        elif name in JOINT_FIELDS:
            out[name] = tuple(size[k] for k in JOINT_FIELDS[name])
        else:
            out[name] = FIELD_SHAPES[name]
    return out


def scenario_to_dict(sc: Scenario) -> dict:
    """A JSON-able record of a scenario (for the files beside results): every array leaf under
    its dotted field name (``"plant.m1"``) as nested lists, and every static field (those of
    a group under their dotted name: ``"obstacle.kind"``)."""
    out = {name: np.asarray(v, np.float64).tolist() for name, v in _field_values(sc)}
    for f in dataclasses.fields(sc):
        v = getattr(sc, f.name)
        if f.metadata.get("static"):
            out[f.name] = v
        elif dataclasses.is_dataclass(v):
            out.update((f"{f.name}.{g.name}", getattr(v, g.name))
                       for g in dataclasses.fields(v) if g.metadata.get("static"))
    return out


# Validation lives in jaxvs.sim.validation; the names stay importable from here.
from .validation import (check_unbatched, is_concrete, start_det_rel,  # noqa: E402,F401
                         traced_validity, validate, validate_static)
