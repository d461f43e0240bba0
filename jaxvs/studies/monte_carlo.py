"""Monte Carlo robustness studies: a base scenario, an uncertainty model and a seed; the
default uncertainty of the paper scenario (and its planar-arm form, docs/model.md §14);
batches of Monte Carlo plants for tuning."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .._checks import SEED_MAX, is_finite_number, is_integer
from ..model.dynamics import Plant, theta_from_plant
from ..sim.scenario import is_arm
from ..errors import ScenarioError, StudyError
from ..sim.scenario import Scenario, check_unbatched, scenario_to_dict, validate
from .uncertainty import Fixed, LogNormal, Normal, UncertaintyModel, Uniform
from .engine import StudyResult, check_chunk, run_study

START_MARGIN = 0.005  # m: default model, starts at least r + 5 mm from the obstacle surface


@dataclasses.dataclass
class MonteCarlo:
    """A Monte Carlo study: base scenario, uncertainty model, seed. ``build(indices)`` gives
    the scenarios of runs ``indices`` (run ``i`` sampled from ``fold_in(PRNGKey(seed), i)``)."""

    base: Scenario
    model: UncertaintyModel
    seed: int = 0

    def __post_init__(self):
        check_base(self.base)
        check_seed(self.seed)
        if not isinstance(self.model, UncertaintyModel):
            self.model = UncertaintyModel(self.model)
        self.model.check_shapes(self.base)
        validate(self.base)

    def build(self, indices):
        return self.model.sample(self.base, jax.random.PRNGKey(self.seed), indices)

    @property
    def noisy(self) -> bool:
        """Whether runs may draw pixel noise (decided without sampling, for
        :func:`~jaxvs.studies.run_study`'s ``noisy``)."""
        return may_draw_noise(self.base, self.model)

    def config(self):
        return {"study": "monte_carlo", "seed": int(self.seed),
                "base": scenario_to_dict(self.base),
                "uncertainty": self.model.describe(self.base)}


def check_seed(seed, what="seed"):
    """A study's seed: an integer (NumPy too) in ``[0, SEED_MAX]`` (as the scripts'
    ``--seed``); raises :class:`~jaxvs.errors.StudyError`."""
    if not is_integer(seed) or not 0 <= seed <= SEED_MAX:
        raise StudyError(f"{what} must be an integer in [0, {SEED_MAX}] (the study also draws "
                         f"pixel noise from {what} + 1), got {seed!r}")
    return int(seed)


def check_base(base, what="base"):
    """A study's base scenario: one run (a :class:`~jaxvs.Scenario` with unbatched leaves),
    checked before any sampling; raises :class:`~jaxvs.ScenarioError`."""
    if not isinstance(base, Scenario):
        raise ScenarioError(f"{what} must be a jaxvs.Scenario (e.g. jaxvs.paper_scenario()), "
                            f"got {type(base).__name__} {base!r:.80}")
    try:
        check_unbatched(base)
    except ScenarioError as exc:
        raise ScenarioError(f"{what} must be one run, the study samples the batch: "
                            f"{exc}") from exc
    return base


def may_draw_noise(base: Scenario, model: UncertaintyModel | None) -> bool:
    """Whether runs of ``base`` sampled by ``model`` may have ``sensor.pixel_noise > 0``: as
    the model's ``Fixed`` value says, True for any other distribution of the field, and as the
    base says when the model leaves the field alone."""
    d = None if model is None else model.dists.get("sensor.pixel_noise")
    if isinstance(d, Fixed):
        return bool(np.any(np.asarray(d.value, np.float64) > 0))
    return d is not None or bool(np.any(np.asarray(base.sensor.pixel_noise) > 0))


def monte_carlo(base: Scenario, model, n_runs, *, seed=0, chunk=256, out_dir=None,
                resume=False, overwrite=False, max_chunks=None, progress=True,
                executor=None) -> tuple[MonteCarlo, StudyResult]:
    """Run a Monte Carlo robustness study.

    Args:
      base: the nominal scenario (unbatched).
      model: an :class:`~jaxvs.studies.uncertainty.UncertaintyModel` or its
        ``{field: distribution}`` (fields and shapes of ``base``: ``"plant.m[2]"`` on a
        three-link arm).
      n_runs: number of runs.
      seed: run ``i`` is sampled from ``fold_in(PRNGKey(seed), i)``; pixel noise, when the
        base has some, is keyed by run from ``seed + 1``.
      chunk: runs per compiled call and per chunk file.
      out_dir: folder for the config and chunk files (None: keep nothing).
      resume: continue the study saved in ``out_dir``.
      overwrite: discard an earlier study's chunks in ``out_dir``.
      max_chunks: stop after this many new chunks.
      progress: show a progress bar.
      executor: run the chunks as tasks of a Dask cluster (a ``dask.distributed.Client`` or
        a scheduler address) or of another executor; this process writes ``out_dir``
        (:func:`~jaxvs.studies.run_study`, :mod:`jaxvs.studies.executor`).

    Returns:
      ``(MonteCarlo, StudyResult)``: the study (``build`` replays its runs) and its metrics.
    """
    check_chunk(chunk)
    mc = MonteCarlo(base, model, seed)
    res = run_study(mc.build, n_runs, chunk=chunk, config=mc.config(), out_dir=out_dir,
                    resume=resume, overwrite=overwrite, max_chunks=max_chunks,
                    noise_seed=seed + 1, noisy=mc.noisy, progress=progress,
                    desc="monte carlo", executor=executor)
    return mc, res


PAPER_PLANT_FIELDS = ("m1", "m2", "lc1", "lc2", "I1", "I2")  # the paper's Plant, scalars
ARM_PLANT_FIELDS = ("m", "lc", "I")  # a planar arm's, (n,) each: every entry on its own


def plant_fields(base=None):
    """The dotted plant fields the default models sample (``±20 %`` each): the paper's
    ``plant.m1, plant.m2, plant.lc1, plant.lc2, plant.I1, plant.I2``, or for a planar arm
    (``base`` a scenario of a :class:`~jaxvs.PlanarArm`, docs/model.md §14) ``plant.m``,
    ``plant.lc``, ``plant.I``, every link's entry drawn independently. The link lengths are
    known to the controller (its kinematics) and are not sampled, as on the paper's arm."""
    names = ARM_PLANT_FIELDS if base is not None and is_arm(base.plant) else PAPER_PLANT_FIELDS
    return tuple(f"plant.{k}" for k in names)


def default_model(spread: float = 1.0, start_margin: float = START_MARGIN,
                  base=None) -> UncertaintyModel:
    """The default uncertainty of the paper scenario (spreads times ``spread``).

    True plant: each of m1, m2, lc1, lc2, I1, I2 uniform ±20 %, a tip payload uniform in
    [0, 1] kg; the controller's theta_hat(0) uniform in [0.6, 1.4] theta (about 40 %
    uncertainty, docs/model.md §7); initial joints normal, 3 deg, conditioned on the start: a run
    whose end effector would start closer than r + 5 mm to the obstacle surface draws its
    joints again (keyed by run and attempt), so no run starts inside the r-zone (the nominal
    start lies r + 9.8 mm away); object path centre normal 1 cm, radius ±10 % (a line path's
    amplitude), speed ±20 %;
    obstacle centre normal 1 cm; true camera depth ±10 % and scale log-normal 5 % (the
    controller keeps the nominal camera: calibration error).

    The obstacle and path draws are not conditioned: the few runs whose path, moved out of
    the r-zone, leaves the arm's reach are told apart when they fail (``unreachable``,
    :mod:`jaxvs.studies.failures`). ``start_margin`` (m) replaces the 5 mm.

    ``base``: the scenario the model is for (None: the paper's). For a planar n-link arm
    (:class:`~jaxvs.PlanarArm`, docs/model.md §14) the same model in the arm's fields:
    :func:`arm_default_model`.
    """
    if base is not None and is_arm(base.plant):
        return arm_default_model(base, spread, start_margin)
    s = float(spread)
    theta = np.asarray(theta_from_plant(Plant()), np.float64)
    d = {f"plant.{k}": Uniform(20 * s) for k in PAPER_PLANT_FIELDS}
    d.update(_common_dists(s, theta, base))
    return UncertaintyModel(d, start_margin=start_margin)


def path_size_field(base=None) -> str:
    """The dotted field of the path's size the default models sample: ``"path.radius"`` of
    a :class:`~jaxvs.CirclePath` (the paper's), ``"path.amplitude"`` of a
    :class:`~jaxvs.LinePath` (a wall scenario's stroke)."""
    path = Scenario().path if base is None else base.path
    return "path.radius" if hasattr(path, "radius") else "path.amplitude"


def _common_dists(s, theta, base=None):
    """Everything of the default model but the plant's link parameters."""
    return {
        "plant.payload": Uniform(low=0.0, high=1.0 * s),
        "theta_hat0": Uniform(low=(1 - 0.4 * s) * theta, high=(1 + 0.4 * s) * theta),
        "q0": Normal(np.radians(3.0) * s),
        "path.center": Normal(0.01 * s),
        path_size_field(base): Uniform(10 * s),
        "path.omega": Uniform(20 * s),
        "obstacle.center": Normal(0.01 * s),
        "camera.depth": Uniform(10 * s),
        "camera.scale": LogNormal(0.05 * s),
    }


def arm_default_model(base, spread: float = 1.0,
                      start_margin: float = START_MARGIN) -> UncertaintyModel:
    """The default uncertainty of a planar n-link arm's scenario ``base`` (docs/model.md
    §14; spreads times ``spread``), :func:`default_model`'s in the arm's fields.

    True plant: every link's mass, centre of mass and inertia (plant.m, plant.lc, plant.I,
    each of the n entries on its own) uniform ±20 %, a tip payload uniform in [0, 1] kg; the
    controller's theta_hat(0) uniform in [0.6, 1.4] theta of the base's arm (3n entries);
    each of the n initial joints normal, 3 deg, conditioned on the start as for the paper's
    arm (r + 5 mm); object path centre normal 1 cm, radius ±10 %, speed ±20 %; obstacle
    centre normal 1 cm; true camera depth ±10 % and scale log-normal 5 %."""
    s = float(spread)
    theta = np.asarray(theta_from_plant(base.plant), np.float64)
    d = {k: Uniform(20 * s) for k in plant_fields(base)}
    d.update(_common_dists(s, theta, base))
    return UncertaintyModel(d, start_margin=start_margin)


def default_model_text(base=None, *, arm=False) -> str:
    """The default uncertainty model (:func:`default_model`) in one paragraph, as the help
    texts and the summaries state it; for a planar arm's ``base`` (or ``arm=True``, no
    scenario built), :func:`arm_default_model`'s."""
    arm = arm or (base is not None and is_arm(base.plant))
    fn = arm_default_model if arm else default_model
    text = fn.__doc__.split("\n\n")[1]
    return " ".join(text.split())


def plant_model(spread=1, base=None) -> UncertaintyModel:
    """The true plant alone (docs/model.md §1): ``m1, m2, lc1, lc2, I1, I2`` each uniform
    ±``20 * spread`` % of the nominal value and a tip payload uniform in
    ``[0, 1 * spread]`` kg; everything else nominal, so the controller keeps its prior
    ``theta_hat0`` (docs/model.md §7). Run ``j`` is the same plant in every study with the
    same seed (common random numbers across controllers, camera timings, gains). For a
    planar arm's ``base`` the arm's ``plant.m``, ``plant.lc``, ``plant.I`` (every entry,
    :func:`plant_fields`)."""
    d = {k: Uniform(20 * spread) for k in plant_fields(base)}
    d["plant.payload"] = Uniform(low=0.0, high=1.0 * spread)
    return UncertaintyModel(d)


def replay(study, runs, *, save_every=20, noise_seed=None):
    """The nominal run (the study's ``base``) and runs ``runs`` of ``study`` (a
    :class:`MonteCarlo`, or anything with ``base`` and ``build``) replayed with their
    trajectories every ``save_every`` steps, in one batch (:func:`~jaxvs.studies.simulate_runs`;
    keyed runs: the same runs as in the study, pixel noise from ``noise_seed``). Returns
    ``(nominal, runs)``: :class:`~jaxvs.Rollout` with NumPy leaves and a leading run axis of
    1 and ``len(runs)`` (``None`` for no runs)."""
    from ..sim.batch import concat
    from .engine import constant_build, simulate_runs

    runs = [int(i) for i in runs]
    both = simulate_runs(lambda idx: concat(constant_build(study.base)([0]),
                                            study.build(idx[1:])),
                         [0, *runs], save_every=save_every, noise_seed=noise_seed)
    nominal = jax.tree_util.tree_map(lambda a: a[:1], both)
    chosen = jax.tree_util.tree_map(lambda a: a[1:], both) if runs else None
    return nominal, chosen


def plant_batch(base: Scenario, seed: int, n: int, percent: float = 20.0) -> Scenario:
    """``n`` Monte Carlo plants around ``base``: ``m1, m2, lc1, lc2, I1, I2`` each scaled by
    ``1 + percent/100 · U[-1, 1]`` (a planar arm: every entry of ``plant.m``, ``plant.lc``,
    ``plant.I``, :func:`plant_fields`), run ``i`` from ``fold_in(PRNGKey(seed), i)`` (via
    :class:`~jaxvs.studies.uncertainty.UncertaintyModel`); ``theta_hat0`` stays the controller's
    nominal prior (docs/model.md §7)."""
    check_base(base)
    seed = check_seed(seed)
    if not is_integer(n) or n < 1:
        raise StudyError(f"n (plants) must be an integer >= 1, got {n!r}")
    if not is_finite_number(percent) or not 0 <= percent < 100:
        raise StudyError(f"percent must be a number in [0, 100) (the masses and lengths stay "
                         f"positive), got {percent!r}")
    model = UncertaintyModel({k: Uniform(float(percent)) for k in plant_fields(base)})
    return model.sample(base, seed, np.arange(int(n)))
