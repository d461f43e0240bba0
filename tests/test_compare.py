"""sweeps/compare_controllers.py: the five controllers x speeds x settings over one plant
sample, resumable, its step check keyed by the study's own noise, bad options refused before
any simulation with a message naming the option.

One tiny comparison (2 plants, 2 speeds, 1 s runs) is run once for the module; the other
tests reuse its folder and its compiled programs."""

import csv
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

import jaxvs
from jaxvs import studies

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--runs", "2", "--speeds", "0.5,2", "--duration", "1", "--no-progress"]
N_ROWS = 5 * 2 * 2 * 2  # controllers x speeds x settings x plants


def _load():
    spec = importlib.util.spec_from_file_location(
        "compare_controllers", ROOT / "sweeps" / "compare_controllers.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


cc = _load()


def _rows(folder):
    with open(folder / "runs.csv", newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare") / "out"
    assert cc.main([*TINY, "--out", str(out)]) == 0
    return out


def test_tiny_comparison_writes_every_controller_and_run(tiny):
    s = json.loads((tiny / "summary.json").read_text())
    assert list(s["controllers"]) == list(cc.CONTROLLERS)
    for name, per in s["controllers"].items():
        assert set(per) == {"description", "ideal", "realistic"}
        for setting in (per["ideal"], per["realistic"]):
            assert set(setting) == {"0.5", "2"}
            for e in setting.values():
                assert e["n_runs"] == 2 and 0.0 <= e["failure_rate"] <= 1.0
                assert set(e["failure_classes"]) == set(studies.FAILURE_CLASSES)
                if e["n_ok"]:
                    assert e["ise"]["median"] > 0 and e["max_tau"]["p95"] > 0
                    assert e["min_clearance"]["min"] <= e["min_clearance"]["median"]
    assert s["seed"] == 0 and s["version"] == jaxvs.__version__ and "run_info" in s
    assert set(s["studies"]) == {"ideal-adaptive-family", "ideal-ibvs",
                                 "realistic-adaptive-family", "realistic-ibvs"}
    rows = _rows(tiny)
    assert len(rows) == N_ROWS
    assert {r["failure_class"] for r in rows} <= {"ok", *studies.FAILURE_CLASSES}
    assert (tiny / "compare_controllers.png").stat().st_size > 0


def test_every_controller_speed_and_setting_gets_the_same_plants(tiny):
    plants = {}
    for r in _rows(tiny):
        vals = tuple(float(r[f]) for f in cc.PLANT_FIELDS)
        plants.setdefault(r["run"], set()).add(vals)
    assert len(plants) == 2 and all(len(v) == 1 for v in plants.values())
    assert plants["0"] != plants["1"]
    # known_dynamics starts from the true plant's theta, the others from the nominal prior.
    st = dict(cc.make_studies(cc_args(TINY)))["ideal-adaptive-family"]
    b = st.build(np.arange(st.n_runs))
    c, _, _ = st.decode(np.arange(st.n_runs))
    theta = np.asarray(jaxvs.theta_from_plant(b.plant))
    kd = c == st.controllers.index("known_dynamics")
    np.testing.assert_allclose(b.theta_hat0[kd], theta[kd], rtol=1e-6)
    np.testing.assert_array_equal(b.theta_hat0[~kd], np.broadcast_to(st.base.theta_hat0,
                                                                      b.theta_hat0[~kd].shape))
    assert np.all(b.gains.Gamma[c == st.controllers.index("fixed_model")] == 0)


def cc_args(argv):
    args = cc.parse([*argv, "--out", "unused"])
    cc.check_options(args)
    return args


def test_resume_loads_every_study_and_a_rerun_without_it_is_refused(tiny, monkeypatch):
    before = json.loads((tiny / "summary.json").read_text())
    assert cc.main([*TINY, "--out", str(tiny), "--resume"]) == 0
    after = json.loads((tiny / "summary.json").read_text())
    assert after["controllers"] == before["controllers"]
    assert all(v["timings"]["chunks_run"] == 0 for v in after["studies"].values())

    def boom(*a, **k):
        raise AssertionError("simulated")

    monkeypatch.setattr(studies, "run_study", boom)
    with pytest.raises(SystemExit) as exc:
        cc.main([*TINY, "--out", str(tiny)])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:  # another config cannot resume this folder
        cc.main([*TINY, "--out", str(tiny), "--resume", "--seed", "1"])
    assert exc.value.code == 2


def test_step_check_keys_the_study_noise(tiny):
    """The step check re-runs chosen runs of a study with their own pixel noise (run_study's
    noise_index, as studies.step_check passes it): runs [3, 1] of the realistic IBVS study,
    re-run so at the study's own step, are its runs bit for bit; keyed by their position
    instead, run 3 draws run 0's noise and differs."""
    st = dict(cc.make_studies(cc_args(TINY)))["realistic-ibvs"]
    with np.load(tiny / "realistic-ibvs" / "chunks" / "chunk_000000.npz") as z:
        assert list(z["indices"]) == list(range(st.n_runs))
        saved = {k: z[k] for k in z.files}
    runs = np.array([3, 1])

    def again(noise_index):
        return studies.run_study(lambda idx: st.build(runs[np.asarray(idx)]), runs.size,
                                 chunk=4, noise_seed=st.seed + 1, noise_index=noise_index,
                                 progress=False).metrics

    m = again(runs)
    for k in studies.METRIC_NAMES:
        np.testing.assert_array_equal(m[k], saved[k][runs], err_msg=k)
    other = again(None)
    assert other["ise"][0] != m["ise"][0] and other["ise"][1] == m["ise"][1]
    with pytest.raises(studies.StudyError, match="noise_index must be 2 integers"):
        studies.run_study(lambda idx: st.build(runs[np.asarray(idx)]), 2,
                          noise_seed=1, noise_index=[3.0, 1.0], progress=False)


BAD = [
    ["--runs", "0"], ["--speeds", "0,1"], ["--speeds", "a"], ["--speeds", ","],
    ["--speeds", "1,1.0"], ["--controllers", "pid"], ["--controllers", "ibvs,ibvs"],
    ["--settings", "lab"], ["--check-step", "1"], ["--duration", "-1"], ["--chunk", "0"],
    ["--set", "foo.bar=1"], ["--set", "path.omega=2"], ["--set", "gains.K=1,2,3"],
    ["--set", "gains.b0=diag:1"], ["--set", "gains.K=diag:1,2,3"],
    ["--set", "lab:sensor.latency=0"], ["--set", "gains.b0"],
    ["--set", "realistic:sensor.latency=0.5"],  # longer than the frame buffer
    ["--set", "ideal:sensor.latency=0.02"],     # needs a digital controller
    ["--dt", "0.0004"],                         # the 1 ms control period is no multiple
    ["--max-chunks", "-1"], ["--set", "frame_buffer=x"],
    ["--resume", "--overwrite"], ["--dtype", "float16"],
]


@pytest.mark.parametrize("bad", BAD, ids=[" ".join(b) for b in BAD])
def test_bad_options_exit_2_before_any_simulation(bad, tmp_path, monkeypatch):
    def boom(*a, **k):
        raise AssertionError("a simulation started")

    monkeypatch.setattr(studies, "run_study", boom)
    with pytest.raises(SystemExit) as exc:
        cc.main([*TINY, "--out", str(tmp_path / "o"), *bad])
    assert exc.value.code == 2
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").rglob("*.npz"))


def test_out_must_be_a_folder(tmp_path, monkeypatch):
    monkeypatch.setattr(studies, "run_study", lambda *a, **k: pytest.fail("simulated"))
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(SystemExit) as exc:
        cc.main([*TINY, "--out", str(f)])
    assert exc.value.code == 2
