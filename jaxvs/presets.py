"""The scenario presets of the scripts and studies, named once: :data:`SCENARIOS` maps a
name to the function of :mod:`jaxvs` that builds it (``--scenario NAME`` of every script in
``sweeps/``: ``getattr(jaxvs, SCENARIOS[NAME])(**changes)``), so a preset added to
:mod:`jaxvs` later is one line of the table. The presets are docs/model.md's: ``paper``
(§2–§8, the paper's Section 6 run), ``realistic`` (§11), ``contour`` and ``wall`` (§5),
``pattern`` (§10), ``three_link`` (§14, a planar three-link arm; :data:`ARM_SCENARIOS`).
Also: a task of the continuous loop on the realistic preset's hardware
(:func:`with_hardware`) and the digital controller's update form (:func:`control_update`,
§11, :data:`CONTROL_UPDATES`)."""

from __future__ import annotations

from .errors import ScenarioError
from .model.features import square_pattern
from .sim import scenario as _scenario
from .sim.digital import CONTROL_UPDATES  # noqa: F401 (re-exported: the update forms)
from .sim.scenario import paper_scenario, realistic_scenario, validate

# --scenario NAME -> the jaxvs function that builds it (keyword arguments replace fields).
SCENARIOS = {
    "paper": "paper_scenario",          # docs/model.md §2–§8, the paper's Section 6 run
    "realistic": "realistic_scenario",  # §11: digital controller, camera timing, hardware
    "contour": "contour_scenario",      # §5: contour tracking around a circular obstacle
    "wall": "wall_scenario",            # §5: contour tracking along a straight wall
    "pattern": "pattern_scenario",      # §10: four feature points, least-squares law
    "three_link": "three_link_scenario",  # §14: a planar three-link arm, two feature points
}

PRESETS_HERE = ("pattern_scenario",)  # built in this module (the others: jaxvs.sim.scenario)

# The presets whose plant is a planar n-link arm (docs/model.md §14): their joint-sized leaves
# (q0, K, Gamma, L, theta_hat0, the plant's link arrays) follow n, so names and sizes are
# checked against the built scenario; the realistic preset's hardware (with_hardware) is the
# paper's two joints' and does not fit them.
ARM_SCENARIOS = ("three_link",)


def pattern_scenario(**changes):
    """The paper scenario observing four feature points in a 4 cm square around the object
    (:func:`jaxvs.square_pattern`) with the least-squares law of docs/model.md §10; ``changes``
    replace fields of the paper scenario first (e.g. ``duration``, ``force_mode``). Validated."""
    sc = paper_scenario(**changes)
    return validate(sc.replace(pattern=square_pattern(sc)))


def preset(name: str):
    """The function of :mod:`jaxvs` that builds the preset ``name`` of :data:`SCENARIOS`
    (:mod:`jaxvs.sim.scenario`'s, or :func:`pattern_scenario` here)."""
    if name not in SCENARIOS:
        raise ScenarioError(f"unknown scenario {name!r}; presets: {', '.join(SCENARIOS)}")
    fn = SCENARIOS[name]
    return globals()[fn] if fn in PRESETS_HERE else getattr(_scenario, fn)


def make_scenario(name: str, **changes):
    """The preset ``name`` of :data:`SCENARIOS` with ``changes`` (validated; a
    :class:`~jaxvs.ScenarioError` names a bad field)."""
    return preset(name)(**changes)


def with_hardware(sc):
    """``sc`` (a preset of the continuous loop) on the realistic preset's hardware
    (docs/model.md §11): its digital controller period, camera timing, noise, quantisation and
    field of view, torque limits and joint friction; every other field kept.
    ``with_hardware(paper_scenario(**kw))`` is ``realistic_scenario(**kw)``. Validated. A
    planar arm's scenario (docs/model.md §14) is refused (:class:`~jaxvs.ScenarioError`): the
    preset's torque limits and friction are the paper's two joints', with no n-link form."""
    check_paper_arm(sc, "the realistic hardware")
    r = realistic_scenario(duration=sc.duration, dt=sc.dt, dtype=sc.dtype)
    return validate(sc.replace(
        control_period=r.control_period, hardware=True, sensor=r.sensor, actuator=r.actuator,
        plant=sc.plant.replace(friction_viscous=r.plant.friction_viscous,
                               friction_coulomb=r.plant.friction_coulomb)))


def check_paper_arm(sc, what):
    """Raise :class:`~jaxvs.ScenarioError` unless ``sc``'s plant is of the realistic preset's
    kind, the paper's arm: ``what`` (e.g. the realistic hardware, docs/model.md §11: its
    torque limits and friction) is defined for that arm only (not, e.g., for a planar n-link
    arm, docs/model.md §14)."""
    own = type(realistic_scenario().plant)
    if type(sc.plant) is not own:
        raise ScenarioError(
            f"{what} (docs/model.md §11: torque limits (250, 100) N m and joint friction of the "
            f"paper's two joints) is defined for the paper's arm only; this scenario's plant is "
            f"a planar {sc.plant.n}-link arm (docs/model.md §14), which has no such preset: set "
            f"its sensor, actuator and friction fields instead")
    return sc


def control_update(sc, form, what="control_update", name=None):
    """``sc`` with its digital controller's update form ``form`` (static, docs/model.md §11);
    a :class:`~jaxvs.ScenarioError` naming ``what`` when ``form`` is not one of
    :data:`CONTROL_UPDATES` or ``sc`` has no digital controller (``control_period = 0``: the
    form would change nothing)."""
    if form not in CONTROL_UPDATES:
        raise ScenarioError(f"{what}: the update form must be one of "
                            f"{', '.join(CONTROL_UPDATES)}, got {form!r}")
    if not sc.control_period:
        which = f"the {name} scenario" if name else "the scenario"
        raise ScenarioError(
            f"{what}: {which} runs the continuous loop (control_period = 0), where the "
            f"update form of a digital controller's states changes nothing; give a scenario "
            f"with a digital controller (e.g. --scenario realistic, docs/model.md §11)")
    return validate(sc.replace(control_update=form))


def hardware_scenario(task=None, **changes):
    """The task of ``task`` (a preset function of the continuous loop, default
    :func:`jaxvs.paper_scenario`) on the realistic preset's hardware, with ``changes``
    (fields, also static ones such as ``control_period``) applied last:
    :func:`jaxvs.realistic_scenario` for the paper's task, :func:`with_hardware` otherwise.
    Validated."""
    if task is None or task is paper_scenario:
        return realistic_scenario(**changes)
    return validate(with_hardware(task(**changes)).replace(**changes))
