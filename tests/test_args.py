"""The scripts' shared command line (jaxvs.cli.args) and the scenario presets
(jaxvs.presets): argument types, the parser preamble, the checks across options, the
registry of presets, the realistic hardware on any task and the update form of the digital
controller (docs/model.md §11)."""

import argparse

import numpy as np
import pytest

import jaxvs
from jaxvs import presets
from jaxvs.cli import args as cli
from jaxvs.sim.scenario import scenario_to_dict


def _type_error(kind, text):
    with pytest.raises(argparse.ArgumentTypeError) as exc:
        kind(text)
    return str(exc.value)


def test_argument_types_name_the_valid_form():
    assert cli.integer(1)("3") == 3 and cli.integer(2, allowed=(0,))("0") == 0
    assert _type_error(cli.integer(1), "1.5") == "must be an integer, got '1.5'"
    assert _type_error(cli.integer(2, allowed=(0,)), "1") == \
        "must be an integer >= 2 or 0, got '1'"
    assert _type_error(cli.seed, "-1") == f"must be an integer in [0, {cli.SEED_MAX}], got '-1'"
    assert cli.number(0, strict=True)("0.5") == 0.5
    assert _type_error(cli.positive, "0") == "must be a number > 0, got '0'"
    assert _type_error(cli.nonnegative, "nan") == "must be a finite number, got 'nan'"
    assert _type_error(cli.number(0, hi=99.0), "120") == "must be a number <= 99, got '120'"
    assert cli.integers("") == [] and cli.integers("3, 5") == [3, 5]
    assert _type_error(cli.integers, "5,x") == "must be comma-separated integers, got '5,x'"
    assert cli.numbers(positive=True)("1.5,6") == [1.5, 6.0]
    assert _type_error(cli.numbers(), "1,a") == "must be comma-separated numbers, got '1,a'"
    assert _type_error(cli.numbers(positive=True), "0,1") == \
        "must be positive finite numbers, got '0,1'"
    forms = cli.names(cli.CONTROL_UPDATES)
    assert forms("euler,rk4") == ("rk4", "euler")  # in the order of the valid names
    for bad in ("", "rk4,rk4", "rk5"):
        assert _type_error(forms, bad) == ("must be a comma-separated list of distinct names "
                                           f"from rk4, rk4_held, euler, got {bad!r}")


def test_the_parser_preamble_and_its_checks(capsys):
    p = cli.parser("x.py", "First line.\n\nThe rest.", out="results/x", chunk=7,
                   scenarios=("paper", "realistic"), options=(*cli.STUDY, "control-update"))
    a = p.parse_args([])
    assert (a.out, a.chunk, a.scenario, a.control_update, a.check_step) == \
        ("results/x", 7, "paper", None, 4)
    assert p.description == "First line." and p.epilog == "The rest."
    assert cli.study_options(a) == dict(seed=0, chunk=7, out_dir="results/x", resume=False,
                                        overwrite=False, max_chunks=None, progress=True,
                                        executor=None)
    with pytest.raises(ValueError, match="not added"):
        cli.parser("x.py", "Doc.", out="o", options=("seed",), chunk=3)
    with pytest.raises(ValueError, match="unknown scenario presets"):
        cli.parser("x.py", "Doc.", out="o", scenarios=("lab",))
    cases = [(["--duration", "0.0015"], "argument --duration/--dt: duration must be a whole "
                                        "number of steps (>= 1) of dt=0.001"),
             (["--process-id", "1"], "--process-id needs --distributed"),
             (["--distributed", "--coordinator", "h"], "--coordinator must be HOST:PORT"),
             (["--seed", "4"], "seed 4 is refused by the script")]
    for argv, msg in cases:
        with pytest.raises(SystemExit) as exc:
            cli.parse(p, argv, lambda a: [(a.seed == 4, "seed 4 is refused by the script")])
        assert exc.value.code == 2 and msg in capsys.readouterr().err


def test_the_tuners_heldout_seed_and_named_errors():
    a = argparse.Namespace(seed=5, heldout_seed=None)
    assert cli.heldout_seed(a) == [(False, "argument --heldout-seed: must differ from --seed "
                                           "(held-out plants)")]
    assert a.heldout_seed == 1005
    a = argparse.Namespace(seed=cli.SEED_MAX, heldout_seed=None)
    assert cli.heldout_seed(a)[0][0]
    assert cli.heldout_seed(argparse.Namespace(seed=3, heldout_seed=3))[0][0]
    with pytest.raises(jaxvs.ScenarioError, match=r"^--horizon 0.0015: duration must be"):
        cli.named("--horizon 0.0015", jaxvs.paper_scenario, duration=0.0015)
    assert cli.named("--x", lambda v: v + 1, 1) == 2


def test_the_registry_builds_every_preset_by_name():
    for name, fn in cli.SCENARIOS.items():
        sc = cli.make_scenario(name, duration=0.1)
        assert cli.preset(name) is getattr(jaxvs, fn) and sc.duration == 0.1
    assert cli.make_scenario("pattern", duration=0.1).pattern.m == 4
    assert cli.make_scenario("contour", duration=0.1).force_mode == "attractive"
    assert cli.make_scenario("realistic", duration=0.1).control_period == 1e-3
    with pytest.raises(jaxvs.ScenarioError, match="unknown scenario 'lab'"):
        cli.make_scenario("lab")
    args = argparse.Namespace(scenario="realistic", duration=0.2, dt=1e-3, dtype="float32",
                              control_update="euler")
    sc = cli.scenario(args)
    assert sc.control_update == "euler" and sc.duration == 0.2
    with pytest.raises(jaxvs.ScenarioError, match=r"^--duration/--dt: dt=0.05 s is too large"):
        cli.scenario(argparse.Namespace(scenario="paper", duration=1.0, dt=0.05))


def test_the_realistic_hardware_on_any_task_and_the_update_form():
    kw = dict(duration=0.5, dt=1e-3, dtype="float32")
    # with_hardware(paper) is realistic_scenario, leaf for leaf and static for static
    assert scenario_to_dict(presets.with_hardware(jaxvs.paper_scenario(**kw))) == \
        scenario_to_dict(jaxvs.realistic_scenario(**kw))
    got = presets.hardware_scenario(jaxvs.wall_scenario, frame_buffer=9, **kw)
    wall = jaxvs.wall_scenario(**kw)
    assert type(got.obstacle).KIND == "wall" and got.frame_buffer == 9 and got.hardware
    np.testing.assert_array_equal(got.q0, wall.q0)
    np.testing.assert_array_equal(got.plant.friction_viscous,
                                  jaxvs.realistic_scenario().plant.friction_viscous)
    assert float(got.sensor.frame_rate) == 50.0 and float(got.sensor.latency) == 0.02
    sc = presets.control_update(jaxvs.realistic_scenario(**kw), "rk4_held")
    assert sc.control_update == "rk4_held"
    with pytest.raises(jaxvs.ScenarioError, match=r"^x: the update form must be one of rk4, "
                                                  r"rk4_held, euler, got 'heun'"):
        presets.control_update(sc, "heun", "x")
    with pytest.raises(jaxvs.ScenarioError, match=r"^--cu euler: the wall scenario runs the "
                                                  r"continuous loop \(control_period = 0\)"):
        presets.control_update(wall, "euler", "--cu euler", "wall")
    assert presets.CONTROL_UPDATES == jaxvs.sim.digital.CONTROL_UPDATES


@pytest.mark.slow
def test_every_preset_a_script_offers_builds_valid_studies():
    """The presets each script offers (--scenario) build studies whose runs are valid
    scenarios, without simulating anything."""
    from jaxvs import studies
    from jaxvs.analysis import sensitivity_study, theory_study
    from jaxvs.sim.batch import validate_batch
    from jaxvs.studies import camera, compare
    from helpers import script_namespace

    offered = {}
    for name in ("monte_carlo", "gain_grid", "camera_study", "compare_controllers",
                 "theory_check", "sensitivity", "tune_gains", "tune_realistic"):
        p = script_namespace(name)["build_parser"]()
        offered[name] = next(a.choices for a in p._actions if a.dest == "scenario")
    assert offered["monte_carlo"] == tuple(cli.SCENARIOS) == offered["gain_grid"]
    for name in offered["monte_carlo"]:  # the default model in the scenario's fields
        sc = cli.make_scenario(name, duration=0.1)
        mc = studies.MonteCarlo(sc, studies.default_model(base=sc))
        validate_batch(mc.build(np.arange(4)))
    for name in offered["camera_study"]:
        for hw in camera.HARDWARE:
            camera.base_scenario(hw, task=cli.preset(name), duration=0.1, frame_buffer=3)
    for name in offered["compare_controllers"]:
        plan = compare.make_studies(settings=compare.SETTINGS, controllers=compare.CONTROLLERS,
                                    speeds=(1.0,), runs=2, seed=0, task=cli.preset(name),
                                    control_updates=("rk4", "euler"), duration=0.1)
        for _, st in plan:
            validate_batch(st.build(np.arange(st.n_runs)))
    for name in offered["theory_check"]:
        theory_study.sweep_batches(cli.make_scenario(name, duration=4.2, dtype="float64"),
                                   studies.plant_model(), 2)
    for name in offered["sensitivity"]:  # a planar arm: the paper preset only
        for which in (("paper",) if name in presets.ARM_SCENARIOS
                      else sensitivity_study.PRESETS):
            sensitivity_study.preset(which, task=cli.preset(name), duration=0.1)
    for name in offered["tune_realistic"]:
        validate_batch(jaxvs.tuning.plant_batch(
            presets.hardware_scenario(cli.preset(name), duration=0.1), 0, 2))
    for name in offered["tune_gains"]:
        validate_batch(jaxvs.tuning.plant_batch(cli.make_scenario(name, duration=0.1), 0, 2))
