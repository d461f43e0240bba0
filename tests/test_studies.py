"""Batched studies (jaxvs.studies, jaxvs.studies.uncertainty): keyed sampling, chunking, resume,
corrupt chunk files, divergence handling, several devices, reports of missing values, and
input errors before compilation.

Every study here uses 0.5 s runs (shorter than the 2 s transient: ``max_err`` is NaN in every
run, which the report tests use) and small chunks, so they share few compiled executables
(the cache in jaxvs.studies.engine is keyed by the per-device batch shape and the device).
"""

import json
import os
import re
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import jaxvs
from jaxvs import studies
from jaxvs.model import workspace
from jaxvs.sim import rollout
from jaxvs.studies.uncertainty import (Fixed, LogNormal, Normal, Uniform, UncertaintyError,
                               UncertaintyModel)

ROOT = Path(__file__).resolve().parents[1]
DURATION = 0.5
CHUNK = 4
N = 10
SEED = 4  # the test model's seed: every run completes its 0.5 s

# The determinism claim of docs/bad_inputs.md, checked exactly (bitwise, NaN == NaN): on one
# platform and jaxlib, a study's metrics do not depend on the chunk size, the device count,
# the process count (tests/test_distributed.py) or a run's lane in the vectorised batch.


def base():
    return jaxvs.paper_scenario(duration=DURATION)


def model():
    # Starts conditioned outside the r-zone (as the default model): a start inside it is
    # another task, which fails at the 1 ms step (run 0 of seed 3 would start 5 cm inside).
    return UncertaintyModel({
        "plant.m1": Uniform(20), "plant.payload": Uniform(low=0.0, high=1.0),
        "theta_hat0": Uniform(30), "q0": Normal(np.radians(2.0)),
        "path.center": Normal(0.01), "path.radius": Uniform(10), "path.omega": Fixed(1.2),
        "obstacle.center": Normal(0.01), "camera.depth": LogNormal(0.05),
        "camera.scale": Uniform(5)}, start_margin=0.005)


@pytest.fixture(scope="module")
def full():
    """The reference study: N runs in chunks of CHUNK, uninterrupted, one device."""
    return studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, progress=False)[1]


def assert_same(a, b):
    """Bitwise equal metrics (NaN where the other has NaN)."""
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_keyed_sampling_independent_of_batch():
    m, sc = model(), base()
    whole = m.sample(sc, 7, np.arange(12))
    part = m.sample(sc, 7, np.arange(5, 9))
    for name in ("plant.m1", "plant.payload", "q0", "theta_hat0", "camera.depth", "path.omega"):
        from jaxvs.studies.uncertainty import get_field
        np.testing.assert_array_equal(get_field(whole, name)[5:9], get_field(part, name))
    assert np.all(whole.path.omega == 1.2)
    assert np.ptp(whole.plant.m1) > 0 and np.all(np.abs(whole.plant.m1 / 23.9 - 1) <= 0.2)
    # A field's draws do not depend on which other fields are sampled.
    only = UncertaintyModel({"plant.m1": Uniform(20)}).sample(sc, 7, np.arange(12))
    np.testing.assert_array_equal(only.plant.m1, whole.plant.m1)
    # Unsampled leaves are the base values.
    np.testing.assert_array_equal(whole.controller.K,
                                  np.broadcast_to(sc.controller.K, (12, 2, 2)))


@pytest.mark.slow
def test_chunk_size_does_not_change_results(full):
    """Chunks of 4 and 3 runs are run as 8 per device, a chunk of 10 as 16: bitwise equal."""
    assert full.complete and full.metrics["ise"].shape == (N,)
    assert np.all(full.metrics["status"] == 0)
    assert full.timings["per_device_batch"] == studies.LANE
    for chunk in (3, N):
        other = studies.monte_carlo(base(), model(), N, seed=SEED, chunk=chunk,
                                    progress=False)[1]
        assert_same(full.metrics, other.metrics)
    assert other.timings["per_device_batch"] == 16


@pytest.mark.slow
def test_lane_does_not_change_results(full):
    """Runs 3..9 of the study as lanes 0..6 of one batch (in the study they were lanes 3, 0,
    1, 2, 3, 0, 1 of chunks of 4): bitwise the same metrics."""
    mc = studies.MonteCarlo(base(), model(), SEED)
    res = studies.run_study(lambda idx: mc.build(np.asarray(idx) + 3), N - 3, chunk=N - 3,
                            noise_seed=SEED + 1, progress=False)
    assert_same({k: v[3:] for k, v in full.metrics.items()}, res.metrics)


@pytest.mark.slow
def test_padding_only_to_what_is_needed():
    """A chunk is padded to a multiple of LANE runs per device, not to the chunk size (the
    50 ms programs of the step-check tests below)."""
    grid, res = studies.gain_grid(jaxvs.paper_scenario(duration=0.05),
                                  {"Lambda": np.array([15.0, 100.0])}, chunk=256,
                                  progress=False)
    assert res.timings["runs_simulated"] == studies.LANE  # 2 runs: one lane block, not 256
    assert res.timings["per_device_batch"] == studies.LANE
    fine = studies.step_check(grid, [1], factor=4, chunk=256)
    assert fine["status"].shape == (1,) and fine["status"][0] == 0


@pytest.mark.slow
def test_resume_equals_uninterrupted(full, tmp_path):
    out = tmp_path / "mc"
    part = studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                               max_chunks=1, progress=False)[1]
    assert not part.complete and part.metrics is None
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk_000000.npz"]
    with pytest.raises(studies.StudyError, match="resume"):  # no silent overwrite
        studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out)
    with pytest.raises(studies.StudyError, match="seed"):    # resume checks the config
        studies.monte_carlo(base(), model(), N, seed=SEED + 1, chunk=CHUNK, out_dir=out,
                            resume=True)
    with pytest.raises(studies.StudyError, match="exclude each other"):
        studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                            resume=True, overwrite=True)
    done = studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                               resume=True, progress=False)[1]
    assert done.complete and done.chunks_loaded == 1 and done.chunks_run == 2
    assert_same(full.metrics, done.metrics)
    saved = json.loads((out / "study_config.json").read_text())
    assert saved["seed"] == SEED and saved["numerics"] == studies.numerics()


@pytest.mark.slow
def test_resume_refuses_other_numerics(tmp_path):
    """Results of another platform or jaxlib are not mixed into a resumed study."""
    out = tmp_path / "mc"
    studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                        max_chunks=1, progress=False)
    cfg = json.loads((out / "study_config.json").read_text())
    cfg["numerics"]["jaxlib"] = "0.0.1"
    (out / "study_config.json").write_text(json.dumps(cfg))
    with pytest.raises(studies.StudyError, match=r"differs in \['numerics'\].*jaxlib"):
        studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                            resume=True, progress=False)
    assert (out / "chunks" / "chunk_000000.npz").exists()  # nothing lost


CORRUPT = {"truncated": lambda b: b[: len(b) // 2], "empty": lambda b: b"",
           "random bytes": lambda b: np.random.default_rng(0).bytes(len(b)),
           "other runs": None}


@pytest.mark.parametrize("kind", list(CORRUPT))
def test_corrupt_chunk_is_set_aside_and_recomputed(full, tmp_path, kind):
    out = tmp_path / "mc"
    studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                        max_chunks=2, progress=False)
    bad = out / "chunks" / "chunk_000001.npz"
    if CORRUPT[kind] is None:  # a readable chunk file holding the runs of chunk 0
        bad.write_bytes((out / "chunks" / "chunk_000000.npz").read_bytes())
    else:
        bad.write_bytes(CORRUPT[kind](bad.read_bytes()))
    original = bad.read_bytes()
    with pytest.warns(studies.StudyWarning, match=r"chunk file .*chunk_000001\.npz cannot be "
                                                  r"used .*moved it to chunk_000001\.npz\."
                                                  r"corrupt .*runs 4-7 again"):
        done = studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                                   resume=True, progress=False)[1]
    assert done.chunks_loaded == 1 and done.chunks_run == 2
    assert_same(full.metrics, done.metrics)
    assert [n["runs"] for n in done.set_aside] == [[4, 7]]
    assert (out / "chunks" / "chunk_000001.npz.corrupt").read_bytes() == original  # kept
    assert bad.exists()  # recomputed


def test_corrupt_config_is_named_and_nothing_is_lost(tmp_path):
    """A truncated or missing study_config.json and a resume whose config no chunk file
    records: refused, naming it (the same config rebuilds it: tests/test_folders.py)."""
    out = tmp_path / "mc"
    studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                        max_chunks=1, progress=False)
    cfg = out / "study_config.json"
    cfg.write_text(cfg.read_text()[:20])
    with pytest.raises(studies.StudyError, match=r"study_config\.json is unreadable .*none "
                                                 r"of its 1 chunk files records"):
        studies.monte_carlo(base(), model(), N, seed=SEED + 1, chunk=CHUNK, out_dir=out,
                            resume=True, progress=False)
    assert (out / "chunks" / "chunk_000000.npz").exists()
    cfg.unlink()
    with pytest.raises(studies.StudyError, match="there is no study_config.json, and none"):
        studies.monte_carlo(base(), model(), N, seed=SEED + 1, chunk=CHUNK, out_dir=out,
                            resume=True, progress=False)


@pytest.mark.parametrize("kind", ["a file", "under a file", "empty path", "other files",
                                  "the current directory"])
def test_bad_out_dir_is_named_before_compiling(tmp_path, kind, monkeypatch):
    traces = rollout.TRACE_COUNT[0]
    f = tmp_path / "f"
    f.write_text("x")
    out, msg = {
        "a file": (f, f"out_dir {f}: exists and is not a folder"),
        "under a file": (f / "sub", f"out_dir {f / 'sub'}: cannot create the folder"),
        "empty path": ("", "out_dir '': an empty path; give the folder for the results (an "
                           "empty path would write them into the current directory)"),
        "other files": (tmp_path, f"out_dir {tmp_path}: holds files that no jaxvs command "
                                  f"writes (f); results go into a folder of their own"),
        "the current directory": (".", "out_dir . (the current directory): holds files that "
                                       "no jaxvs command writes (f)")}[kind]
    monkeypatch.chdir(tmp_path if kind == "the current directory" else ROOT)
    with pytest.raises(studies.StudyError, match=re.escape(msg)):
        studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out)
    assert rollout.TRACE_COUNT[0] == traces
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]  # nothing written


def test_out_dir_of_an_earlier_study_needs_its_marker(tmp_path):
    """A folder holding what jaxvs writes (reports, figures, chunks, study folders) is an
    output folder when it carries jaxvs's marker (whatever else it holds); without the
    marker it is refused, and so is any folder that holds other files, lock file or not."""
    from jaxvs._io import LOCK_NAME, check_out_dir, mark_folder

    old = tmp_path / "old"
    (old / "chunks").mkdir(parents=True)
    (old / "ideal" / "chunks").mkdir(parents=True)
    for name in ("summary.json", "runs.csv", "monte_carlo_ecdf.png", "trajectories.npz",
                 ".runs.csv.x1y2.tmp", "ideal/study_config.json"):
        (old / name).write_text("")
    with pytest.raises(studies.StudyError, match=r"holds files \(\.runs\.csv\.x1y2\.tmp, "
                                                 r"chunks/, ideal/, monte_carlo_ecdf\.png, "
                                                 r"runs\.csv, \.\.\. \(7 entries\)\) but no "
                                                 r"\.jaxvs-folder\.json"):
        check_out_dir(old, "out_dir")
    (old / "notes.txt").write_text("mine")
    (old / LOCK_NAME).write_text("")
    with pytest.raises(studies.StudyError, match=r"holds files that no jaxvs command writes "
                                                 r"\(notes\.txt\)"):
        check_out_dir(old, "out_dir")
    mark_folder(old, "out_dir", command="monte_carlo")
    assert check_out_dir(old, "out_dir") == old


HOLD = ("import sys, time\n"
        "from jaxvs._io import acquire_lock\n"
        "acquire_lock(sys.argv[1], 'out_dir')\n"
        "print('locked', flush=True)\n"
        "time.sleep(600)\n")


def hold_lock(folder):
    """A process holding the lock of ``folder`` (its pid once it holds it)."""
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], cwd=ROOT,
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


@pytest.mark.slow
def test_a_second_writer_is_refused_and_a_stale_lock_is_reported(full, tmp_path):
    """Two studies into one folder: the second is refused at once, naming the holder. The
    holder killed (a crash): its lock is stale; a new study says so and how to go on, and a
    resume takes the lock over with a warning and completes the study."""
    out = tmp_path / "mc"
    studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                        max_chunks=1, progress=False)
    saved = (out / "chunks" / "chunk_000000.npz").read_bytes()
    holder = hold_lock(out)
    try:
        with pytest.raises(studies.StudyError,
                           match=rf"out_dir {re.escape(str(out))}: another command is writing "
                                 rf"to this folder \(pid {holder.pid} on host "
                                 rf"{re.escape(socket.gethostname())}, started "
                                 rf"\d{{4}}-\d\d-\d\dT[\d:]+Z, command .*\); wait for it "
                                 rf"to end, or give another out_dir"):
            studies.monte_carlo(base(), model(), N, seed=SEED + 1, chunk=CHUNK, out_dir=out,
                                overwrite=True, progress=False)
    finally:
        holder.kill()
        holder.wait()
    assert (out / "chunks" / "chunk_000000.npz").read_bytes() == saved  # untouched
    with pytest.raises(studies.StudyError,
                       match=r"ended without releasing the folder's lock \(that process no "
                             r"longer runs: it crashed or was killed\); what it finished is "
                             r"kept: rerun with --resume"):
        studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                            progress=False)
    with pytest.warns(studies.StudyWarning, match=rf"pid {holder.pid} .*ended without "
                                                  rf"releasing .*taking the lock over"):
        done = studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                                   resume=True, progress=False)[1]
    assert done.complete and done.chunks_loaded == 1
    assert_same(full.metrics, done.metrics)
    from jaxvs._io import LOCK_NAME
    assert (out / LOCK_NAME).read_text() == ""  # released


def _alter(kind, out):
    """Chunk file 1 of the study in ``out``, changed as ``kind`` says."""
    path = out / "chunks" / "chunk_000001.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    if kind == "ise doubled":
        arrays["ise"] = 2 * arrays["ise"]
    elif kind == "no checksum":  # as written before chunk files had one
        del arrays["checksum"], arrays["config_checksum"]
    else:  # another study's chunk 1 (seed + 1), with its own valid checksum
        other = out.parent / "other"
        studies.monte_carlo(base(), model(), N, seed=SEED + 1, chunk=CHUNK, out_dir=other,
                            max_chunks=2, progress=False)
        with np.load(other / "chunks" / "chunk_000001.npz") as z:
            arrays = {k: z[k] for k in z.files}
    np.savez(path, **arrays)


@pytest.mark.parametrize("kind", ["ise doubled", "another study", "no checksum"])
def test_a_chunk_that_fails_its_checksum_is_recomputed(full, tmp_path, kind):
    """A chunk file of valid format whose values changed, another study's chunk, or one
    without checksums: set aside with a warning naming it and why, and computed again."""
    out = tmp_path / "mc"
    studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                        max_chunks=2, progress=False)
    _alter(kind, out)
    why = {"ise doubled": "its values do not match its checksum (the file was changed after "
                          "it was written)",
           "another study": "belongs to another study: its config checksum is not that of "
                            "study_config.json",
           "no checksum": "carries no checksum (written before chunk files had one), so its "
                          "values cannot be checked"}[kind]
    with pytest.warns(studies.StudyWarning,
                      match=rf"chunk file .*chunk_000001\.npz cannot be used \({re.escape(why)}"
                            rf"\); moved it to chunk_000001\.npz\.corrupt and computing its "
                            rf"runs 4-7 again"):
        done = studies.monte_carlo(base(), model(), N, seed=SEED, chunk=CHUNK, out_dir=out,
                                   resume=True, progress=False)[1]
    assert done.chunks_loaded == 1 and done.chunks_run == 2
    assert_same(full.metrics, done.metrics)
    assert (out / "chunks" / "chunk_000001.npz.corrupt").exists()


@pytest.mark.slow
def test_a_large_study_builds_only_the_chunks_it_runs():
    """10 million runs in chunks of 8: sampling and validation are streamed with the
    simulation, so two chunks run after building chunks 0 and 1 only (before, all 1.25
    million chunks were built and validated first)."""
    sc = jaxvs.paper_scenario(duration=0.05)
    built = []

    def build(idx):
        built.append((int(idx[0]), int(idx[-1])))
        assert len(built) <= 3, "built a chunk that does not run"
        return studies.constant_build(sc)(idx)

    res = studies.run_study(build, 10**7, chunk=8, max_chunks=2, progress=False)
    assert built == [(0, 7), (8, 15)]
    assert not res.complete and res.chunks_run == 2 and res.timings["runs_computed"] == 16


@pytest.mark.slow
def test_a_bad_sample_fails_when_its_chunk_comes_up_and_finished_chunks_are_kept(full,
                                                                                  tmp_path):
    """Run 9 (chunk 2) is not a valid scenario: the study stops with its message when chunk 2
    comes up, after writing chunks 0 and 1; a resume with a valid run 9 completes it."""
    out = tmp_path / "mc"
    mc = studies.MonteCarlo(base(), model(), SEED)

    def build(idx):
        b = mc.build(idx)
        return b.replace(plant=b.plant.replace(m1=np.where(idx == 9, -1.0, b.plant.m1)))

    kw = dict(chunk=CHUNK, config=mc.config(), out_dir=out, noise_seed=SEED + 1,
              progress=False)
    with pytest.raises(jaxvs.ScenarioError, match=r"^run 9: plant\.m1 must be > 0, got min -1$"):
        studies.run_study(build, N, **kw)
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk_000000.npz",
                                                                   "chunk_000001.npz"]
    done = studies.run_study(mc.build, N, resume=True, **kw)
    assert done.chunks_loaded == 2 and done.chunks_run == 1
    assert_same(full.metrics, done.metrics)


@pytest.mark.slow
def test_noise_is_decided_without_building_every_chunk():
    """Whether runs draw pixel noise (the compiled program takes keys) is the study's
    structure (MonteCarlo.noisy, GainGrid.noisy), or the first chunk's when run_study is not
    told: a later run with noise in a study set up without is refused, naming it."""
    sc = jaxvs.paper_scenario(duration=0.05)
    loud = sc.replace(sensor=sc.sensor.replace(pixel_noise=0.5))
    assert not studies.MonteCarlo(sc, model(), 0).noisy
    assert studies.MonteCarlo(loud, model(), 0).noisy
    assert not studies.MonteCarlo(loud, {"sensor.pixel_noise": Fixed(0.0)}, 0).noisy
    assert studies.MonteCarlo(sc, {"sensor.pixel_noise": Uniform(low=0.1, high=1.0)}, 0).noisy
    assert studies.GainGrid(sc, {"sensor.pixel_noise": [0.0, 0.5]}).noisy
    assert not studies.GainGrid(loud, {"sensor.pixel_noise": [0.0, 0.0]}).noisy
    assert not studies.GainGrid(sc, {"K": [50.0, 100.0]}).noisy

    def build(idx):  # runs 8 and later have noise
        b = studies.constant_build(sc)(idx)
        return b.replace(sensor=b.sensor.replace(pixel_noise=np.where(idx >= 8, 0.5, 0.0)))

    with pytest.raises(studies.StudyError, match=r"^run 8: sensor\.pixel_noise > 0 in a study "
                                                 r"set up without pixel noise \(its first "
                                                 r"chunk has none\); pass noisy=True"):
        studies.run_study(build, 16, chunk=8, noise_seed=1, progress=False)
    with pytest.raises(studies.StudyError, match=r"run 8: .*\(noisy=False\)"):
        studies.run_study(build, 16, chunk=8, noise_seed=1, noisy=False, progress=False)


def test_diverging_run_is_flagged_and_isolated(full):
    # Lambda = 3000 / s makes the reference velocity explode: joint overspeed within 0.5 s.
    grid, res = studies.gain_grid(base(), {"Lambda": [15.0, 3000.0]}, model=model(),
                                  mc_runs=2, seed=SEED, chunk=CHUNK, progress=False)
    m = res.metrics
    assert list(m["status"][:2]) == [0, 0]
    assert np.all(m["status"][2:] == rollout.OVERSPEED)
    assert jaxvs.describe_status(m["status"][2]) == "joint speed above max_joint_speed"
    assert np.all(np.isfinite(m["t_fail"][2:])) and np.all(m["t_fail"][2:] < DURATION)
    # The stable point's runs are the Monte Carlo runs 0 and 1 (same samples), bit for bit.
    for k in studies.METRIC_NAMES:
        np.testing.assert_array_equal(m[k][:2], full.metrics[k][:2], err_msg=k)
        # max_err is NaN: these 0.5 s runs end before the 2 s transient (no window).
        assert k in ("t_fail", "max_err") or np.all(np.isfinite(m[k][:2]))
    rep = studies.summarize(m)
    assert rep["frac_diverged"] == 0.5
    assert rep["diverged_reasons"] == {"joint speed above max_joint_speed": 2}
    ok = studies.summarize({k: v[:2] for k, v in m.items()})
    assert rep["metrics"] == ok["metrics"]  # percentiles over the runs that did not diverge
    table = studies.grid_table(grid, res)
    assert list(table["frac_diverged"]) == [0.0, 1.0]
    assert np.isnan(table["mean_ise"][1]) and table["reasons"][1] != "ok"
    best = studies.best_point(table)
    assert best is None or best["Lambda"] == 15.0
    assert list(studies.worst_runs(m, 2)) in ([2, 3], [3, 2])


@pytest.mark.slow
def test_three_devices_equal_one_device(full, tmp_path):
    """3 host devices (a subprocess with XLA_FLAGS): chunks of 10 put 8 runs on device 0 and
    2 on device 1 (device 2 holds padding only and is not run), chunks of 4 use device 0
    alone; every device runs the one-device program, so the metrics are bitwise those of one
    device."""
    script = textwrap.dedent(f"""
        import jax, numpy as np, sys
        jax.config.update("jax_enable_x64", True)  # as tests/conftest.py
        sys.path.insert(0, {str(ROOT / 'tests')!r})
        import test_studies as t
        from jaxvs import studies
        assert jax.device_count() == 3, jax.devices()
        out = {{}}
        for chunk in (10, 4):
            r = studies.monte_carlo(t.base(), t.model(), t.N, seed=t.SEED, chunk=chunk,
                                    progress=False)[1]
            assert r.timings["devices"] == 3 and r.timings["per_device_batch"] == 8
            out.update({{f"{{k}}_{{chunk}}": v for k, v in r.metrics.items()}})
        np.savez({str(tmp_path / 'three.npz')!r}, **out)
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_force_host_platform_device_count=3")
    subprocess.run([sys.executable, "-c", script], check=True, env=env, cwd=ROOT, timeout=300)
    with np.load(tmp_path / "three.npz") as z:
        for chunk in (10, 4):
            assert_same(full.metrics, {k: z[f"{k}_{chunk}"] for k in full.metrics})


def test_per_device_batch():
    """Runs per device: the least multiple of LANE that holds a device's share."""
    pdb = studies.engine.per_device_batch
    assert pdb(1, 2) == 8 and pdb(64, 2) == 32
    assert pdb(250, 2) == 128 and pdb(250, 1) == 256 and pdb(200, 3) == 72


def test_reports_say_na_for_missing_values(full, tmp_path):
    """0.5 s runs do not outlast the 2 s transient: max_err is NaN in every run. The report
    gives None ("n/a" in CSV, null in JSON), never NaN percentiles; t_fail of a run that did
    not fail is null; the plots skip the missing values."""
    from jaxvs.plots import studies as study_plots
    from jaxvs._io import write_json

    m = full.metrics
    assert np.all(np.isnan(m["max_err"])) and np.all(m["status"] == 0)
    rep = studies.summarize(m)
    assert rep["metrics"]["max_err"] is None
    assert "transient" in rep["metrics_unavailable"]["max_err"]
    assert rep["metrics"]["ise"]["n"] == N and np.isfinite(rep["metrics"]["ise"]["p50"])
    table = studies.percentiles_table(rep)
    row = table["metric"].index("max_err")
    assert all(table[c][row] is None for c in table if c != "metric")
    csv = studies.table_csv(table)
    assert "nan" not in csv and "max_err,n/a" in csv
    rec = studies.run_record(m, 0)
    assert rec["max_err"] is None and rec["t_fail"] is None and rec["reason"] == "ok"
    write_json(tmp_path / "s.json", {"summary": rep, "run": rec})
    text = (tmp_path / "s.json").read_text()
    assert "NaN" not in text and '"nan"' not in text and '"inf"' not in text
    nominal = {k: float(v[0]) for k, v in m.items()}
    study_plots.metric_ecdfs(m, nominal)
    study_plots.metric_histograms(m, nominal)
    # A grid table keeps NaN for the missing mean (numbers), and best_point skips it.
    table = {"frac_diverged": np.zeros(2), "frac_zone_entered": np.zeros(2),
             "mean_max_err": np.array([np.nan, np.nan]), "point": np.arange(2)}
    assert studies.best_point(table, metric="max_err") is None
    with pytest.raises(studies.StudyError, match="zone margin"):
        studies.summarize(m, zone_margin=float("nan"))
    with pytest.raises(studies.StudyError, match="zone margin"):
        studies.summarize(m, zone_margin=-0.01)


def test_worst_runs_rule():
    """Controller divergences first (latest failure first), then completed runs by ISE; a
    step-limited failure at t = 0 and the other failure classes are left out."""
    classes = np.array(["step_limited", "ok", "controller_divergence", "ok",
                        "controller_divergence", "started_in_zone", "ok"])
    m = {"status": np.array([2, 0, 2, 0, 2, 2, 0]),
         "t_fail": np.array([0.0, np.inf, 0.3, np.inf, 1.2, 0.0, np.inf]),
         "ise": np.array([9.0, 5.0, 8.0, 7.0, 1.0, 9.0, np.nan])}
    assert list(studies.worst_runs(m, 4, classes=classes)) == [4, 2, 3, 1]
    assert list(studies.worst_runs(m, 10, classes=classes)) == [4, 2, 3, 1, 6]
    assert list(studies.worst_runs(m, 3)) == [0, 5, 2]  # without classes: earliest failure


def test_bad_input_raises_before_compiling():
    traces = rollout.TRACE_COUNT[0]
    sc = base()
    with pytest.raises(studies.StudyError, match="unknown field name 'Kp'"):
        studies.gain_grid(sc, {"Kp": [1.0]})
    with pytest.raises(studies.StudyError, match="index 2 out of range"):
        studies.gain_grid(sc, {"Kk[2]": [1.0]})
    with pytest.raises(studies.StudyError, match="empty range"):
        studies.gain_grid(sc, {"K": []})
    with pytest.raises(studies.StudyError, match="empty range"):
        studies.parse_range("10:100:0")
    with pytest.raises(studies.StudyError, match="same entry"):
        studies.gain_grid(sc, {"K": [1.0], "K[0]": [2.0]})
    with pytest.raises(UncertaintyError, match="std must be >= 0"):
        studies.monte_carlo(sc, {"q0": Normal(-0.1)}, 4)
    with pytest.raises(UncertaintyError, match="unknown scenario field 'plant.m3'"):
        UncertaintyModel({"plant.m3": Uniform(10)})
    with pytest.raises(UncertaintyError, match="low must be <= high"):
        UncertaintyModel({"plant.payload": Uniform(low=1.0, high=0.5)})
    with pytest.raises(studies.StudyError, match="chunk"):
        studies.monte_carlo(sc, model(), 4, chunk=0)
    with pytest.raises(studies.StudyError, match="chunk"):
        studies.gain_grid(sc, {"K": [100.0]}, chunk=0)
    # A grid point whose dt is unstable for the velocity filter names the field.
    with pytest.raises(jaxvs.ScenarioError, match=r"grid point 1 .*gains\.b0/gains\.b1"):
        studies.gain_grid(sc, {"b0": [4e4, 1e8]})
    # A sample outside a field's valid range names the run and the field.
    with pytest.raises(jaxvs.ScenarioError, match=r"run \d+: plant\.m1 must be > 0"):
        studies.monte_carlo(sc, {"plant.m1": Normal(30.0)}, 40, chunk=CHUNK)
    assert rollout.TRACE_COUNT[0] == traces


def test_model_and_study_inputs_name_what_is_wrong():
    """The raw errors of the issue, now named before anything is sampled or compiled: a
    model given a list, parameters that are strings or bools, a std of the wrong shape, a
    seed that is a string or negative, a batched base scenario, an empty plant batch; and
    NumPy scalars accepted where a number or an integer is asked."""
    traces = rollout.TRACE_COUNT[0]
    sc = base()
    with pytest.raises(UncertaintyError, match=r"^dists must be a mapping \{dotted field name: "
                                               r"distribution\}, .*got list \["):
        UncertaintyModel([("plant.m1", Uniform(20))])
    with pytest.raises(UncertaintyError, match=r"^plant\.m1: Uniform percent must be a real "
                                               r"number or array of real numbers, got '20' "
                                               r"\(of type str\)$"):
        UncertaintyModel({"plant.m1": Uniform("20")})
    with pytest.raises(UncertaintyError, match=r"Uniform percent .*got True \(a bool\)$"):
        UncertaintyModel({"plant.m1": Uniform(True)})
    with pytest.raises(UncertaintyError, match=r"^q0: Normal std of shape \(3,\) does not fit "
                                               r"the field shape \(2,\)"):
        studies.monte_carlo(sc, {"q0": Normal(np.ones(3))}, 4)
    for seed in ("0", -1, 2**31):
        with pytest.raises(studies.StudyError, match=r"^seed must be an integer in \[0, "
                                                     r"2147483646\] \(the study also draws "
                                                     rf"pixel noise from seed \+ 1\), got "
                                                     rf"{re.escape(repr(seed))}$"):
            studies.monte_carlo(sc, model(), 4, seed=seed)
    batched = studies.plant_batch(sc, 0, 2)
    with pytest.raises(jaxvs.ScenarioError, match=r"^base must be one run, the study samples "
                                                  r"the batch: plant\.m1 has shape \(2,\)"):
        studies.monte_carlo(batched, model(), 4)
    with pytest.raises(jaxvs.ScenarioError, match=r"^base must be one run"):
        studies.gain_grid(batched, {"K": [50.0, 100.0]})
    for n in (0, -1):
        with pytest.raises(studies.StudyError, match=rf"^n \(plants\) must be an integer >= 1, "
                                                     rf"got {n}$"):
            studies.plant_batch(sc, 0, n)
    plants = studies.plant_batch(sc, np.int64(1), np.int64(3), np.float32(20.0))
    assert plants.plant.m1.shape == (3,)
    UncertaintyModel(model().dists, start_margin=np.float32(0.005))
    studies.summarize({k: np.zeros(2) for k in (*studies.METRIC_NAMES, "obstacle_r")},
                      zone_margin=np.float32(0.01))
    assert rollout.TRACE_COUNT[0] == traces


def test_names_are_parsed_in_one_place_and_refused_naming_the_field():
    """Axes, uncertainty models, the tuner and gain sets read names through jaxvs.sim.fields:
    a malformed name, the same leaf under two of its names, a 2-D leaf that is not a matrix
    gain as an axis, a gain set of the wrong shape, an entry of a tuned gain, a field that is
    not a gain; nothing compiles."""
    from jaxvs import tuning
    from jaxvs.studies.axes import with_gains

    traces = rollout.TRACE_COUNT[0]
    sc = base()
    malformed = (r"malformed field name 'K\[': a dotted name with an optional entry, e.g. "
                 r"'plant\.m1', 'q0\[1\]', 'controller\.K\[0\]'$")
    with pytest.raises(studies.StudyError, match="^" + malformed):
        studies.gain_grid(sc, {"K[": [1.0]})
    with pytest.raises(UncertaintyError, match="^uncertainty model: " + malformed):
        UncertaintyModel({"K[": Uniform(1)})
    for names, what in ((("theta_hat0", "controller.theta_hat0"), r"controller\.theta_hat0"),
                        (("K[0]", "gains.K[0]"), r"controller\.K\[0\]")):
        with pytest.raises(UncertaintyError, match=rf"^the uncertainty model samples {what} "
                                                   rf"twice: '{re.escape(names[0])}' and "
                                                   rf"'{re.escape(names[1])}'$"):
            UncertaintyModel({k: Uniform(1) for k in names})
    with pytest.raises(UncertaintyError, match=r"^the uncertainty model samples K and its entry "
                                               r"'controller\.K\[1\]' \(both controller\.K\)"):
        UncertaintyModel({"K": Uniform(1), "controller.K[1]": Uniform(1)})
    three = jaxvs.three_link_scenario()
    with pytest.raises(studies.StudyError, match=r"^pattern\.offsets has shape \(2, 2\): only "
                                                 r"scalars, vectors and square matrices of the "
                                                 r"control law can be grid axes$"):
        studies.gain_grid(three, {"pattern.offsets": [0.01]})
    with pytest.raises(studies.StudyError, match=r"^gains: K has shape \(3,\); give \(2, 2\) or "
                                                 r"its diagonal \(2,\)$"):
        with_gains(sc, {"K": [1.0, 2.0, 3.0]})
    with pytest.raises(studies.StudyError, match=r"^gains: b0 has shape \(2,\); give a number$"):
        with_gains(sc, {"b0": [1.0, 2.0]})
    with pytest.raises(tuning.TuningError, match=r"^unknown gain name 'K\[0\]' \(a gain is tuned "
                                                 r"whole: a matrix on its diagonal\); tunable "
                                                 r"gains are Lambda, K, "):
        tuning.parametrize("K[0]", sc)
    with pytest.raises(studies.StudyError, match=r"^'sensor\.latency' is not a gain \(a leaf of "
                                                 r"the control law, controller\.\*, or of the "
                                                 r"filters, gains\.\*\)$"):
        studies.parse_gain_name("sensor.latency")
    # a gain set: short, old and dotted names, a whole value, a diagonal or one number
    got = with_gains(sc, {"K": [1.0, 2.0], "gains.Lambda": 3.0 * np.eye(2), "controller.L": 1e-3,
                          "Kk[1]": 40.0, "b0": 3e4})
    np.testing.assert_array_equal(got.controller.K, np.diag([1.0, 2.0]))
    np.testing.assert_array_equal(got.controller.Lambda, 3.0 * np.eye(2))
    np.testing.assert_array_equal(got.controller.L, 1e-3 * np.eye(7))
    np.testing.assert_array_equal(got.gains.Kk, [30.0, 40.0])
    assert float(got.gains.b0) == 3e4
    assert rollout.TRACE_COUNT[0] == traces


def test_gain_addressing():
    batched = studies.constant_build(jaxvs.paper_scenario())(np.arange(2))
    out = studies.set_gain(batched, "K[1]", [7.0, 8.0])
    np.testing.assert_array_equal(out.controller.K[:, 1, 1], [7.0, 8.0])
    np.testing.assert_array_equal(out.controller.K[:, 0, 0], [100.0, 100.0])
    out = studies.set_gain(batched, "Gamma", [2.0, 3.0])
    np.testing.assert_array_equal(out.controller.Gamma[1], 3.0 * np.eye(7))
    out = studies.set_gain(batched, "Kk", [5.0, 6.0])
    np.testing.assert_array_equal(out.gains.Kk, [[5.0, 5.0], [6.0, 6.0]])
    # the old and the dotted names of a gain address the same leaf
    for name in ("gains.K[1]", "controller.K[1]"):
        np.testing.assert_array_equal(
            studies.set_gain(batched, name, [7.0, 8.0]).controller.K,
            studies.set_gain(batched, "K[1]", [7.0, 8.0]).controller.K)
    with pytest.raises(studies.StudyError, match="'sensor.latency' is not a gain"):
        studies.set_gain(batched, "sensor.latency", [0.0, 0.0])
    pts = studies.grid_points({"Lambda": [1.0, 2.0], "b1": [3.0, 4.0, 5.0]})
    assert len(pts["Lambda"]) == 6 and list(pts["b1"][:3]) == [3.0, 4.0, 5.0]
    one = studies.grid_points({"Lambda": [1.0, 2.0], "b1": [3.0]}, mode="one_at_a_time")
    assert np.isnan(one["b1"][0]) and np.isnan(one["Lambda"][2])
    np.testing.assert_allclose(studies.parse_range("log:1:100:3"), [1.0, 10.0, 100.0])


def test_plots_smoke(full):
    from jaxvs.plots import studies as study_plots
    nominal = {k: v[0] for k, v in full.metrics.items()}
    study_plots.metric_ecdfs(full.metrics, nominal)
    study_plots.metric_histograms(full.metrics, nominal)
    table = {"a": np.repeat([1.0, 2.0], 2), "b": np.tile([3.0, 4.0], 2),
             "mean_ise": np.array([1.0, 2.0, 3.0, np.nan]), "frac_diverged": np.array(
                 [0, 0, 0, 1.0]), "frac_zone_entered": np.zeros(4),
             "mean_max_err": np.ones(4), "worst_min_clearance": np.ones(4),
             "mean_max_tau": np.ones(4)}
    study_plots.grid_heatmap(table, "a", "b", best={"a": 1.0, "b": 3.0})
    study_plots.grid_lines(table, ["a", "b"])


@pytest.mark.slow
@pytest.mark.parametrize("script", ["monte_carlo.py", "gain_grid.py"])
def test_script_help(script):
    out = subprocess.run([sys.executable, str(ROOT / "sweeps" / script), "--help"],
                         capture_output=True, text=True, check=True, timeout=60).stdout
    for flag in ("--out", "--seed", "--chunk", "--resume", "--distributed"):
        assert flag in out
    assert ("--runs" in out) == (script == "monte_carlo.py")


@pytest.mark.slow
def test_step_check_tells_integrator_limits_from_controller_limits():
    """Lambda = 100 with K = 100 diverges at the first step at dt = 1 ms (the start-up
    adaptation is too stiff for the fixed step) but runs at dt / 4; the paper's gains are
    unaffected."""
    base = jaxvs.paper_scenario(duration=0.05)
    grid, res = studies.gain_grid(base, {"Lambda": np.array([15.0, 100.0])}, chunk=4,
                                  progress=False)
    np.testing.assert_array_equal(res.metrics["status"] != 0, [False, True])
    fine = studies.step_check(grid, [0, 1], factor=4, chunk=4)
    np.testing.assert_array_equal(fine["status"], [0, 0])
    # ISE is a left-rectangle sum (first order in dt) of an error falling fast from 116 px in
    # these 50 ms: dt and dt/4 differ by 1.1 % (measured 1.06 %).
    np.testing.assert_allclose(fine["ise"][0], res.metrics["ise"][0], rtol=2e-2)


def _start_clearance(batch):
    """|p(q0) - c| - rho (m) from the forward kinematics of docs/model.md §1, written out
    here."""
    q1, q2 = batch.q0[:, 0], batch.q0[:, 1]
    l1, l2 = batch.plant.l1, batch.plant.l2
    p = np.stack([l1 * np.sin(q1) + l2 * np.sin(q1 + q2),
                  -l1 * np.cos(q1) - l2 * np.cos(q1 + q2)], -1)
    return np.linalg.norm(p - batch.obstacle.center, axis=-1) - batch.obstacle.radius


@pytest.mark.slow
def test_failure_classes_tell_step_limits_from_controller_limits():
    """The 50 ms runs of the step-check test (same compiled programs): Lambda = 100 fails at
    dt only (step_limited), Lambda = 3000 at dt / 4 too (controller_divergence)."""
    base = jaxvs.paper_scenario(duration=0.05)
    grid, res = studies.gain_grid(base, {"Lambda": np.array([15.0, 100.0, 3000.0])}, chunk=4,
                                  progress=False)
    f = studies.check_failures(grid, res, factor=4, chunk=4)
    assert list(f.classes) == ["ok", "step_limited", "controller_divergence"]
    assert f.counts() == {"controller_divergence": 1, "step_limited": 1, "started_in_zone": 0,
                          "unreachable": 0, "not_checked": 0}
    assert list(f.checked) == [1, 2] and list(f.fine_status() == 0) == [False, True, False]
    rep = studies.summarize(res.metrics, failures=f)
    assert rep["n_diverged"] == 2 and rep["n_controller_divergence"] == 1
    assert rep["frac_controller_divergence"] == pytest.approx(1 / 3)
    assert rep["started_in_zone"] == 0 and rep["failure_classes"] == f.counts()
    table = studies.grid_table(grid, res, failures=f)
    assert list(table["n_step_limited"]) == [0, 1, 0]
    assert list(table["n_controller_divergence"]) == [0, 0, 1]
    runs = studies.runs_table(res, failures=f)
    assert list(runs["failure_class"]) == list(f.classes)
    # Without a step check the failures are not told apart.
    unchecked = studies.check_failures(grid, res, factor=0)
    assert list(unchecked.classes) == ["ok", "not_checked", "not_checked"]
    assert unchecked.fine is None


@pytest.mark.slow
def test_runs_started_in_the_zone_are_classed_apart():
    """q0 with 3 deg noise and no redraw: runs 0, 2 and 7 of seed 2 start inside the r-zone.
    With Lambda = 100 over 50 ms (as above) every run fails at dt; the ones that started in
    the zone are started_in_zone whatever the step check says, the others step_limited or
    controller_divergence as their re-run at dt / 4 says."""
    base = jaxvs.paper_scenario(duration=0.05,
                                controller=jaxvs.AdaptiveLaw(Lambda=100.0 * np.eye(2)))
    model = UncertaintyModel({"q0": Normal(np.radians(3.0))})
    mc, res = studies.monte_carlo(base, model, 8, seed=2, chunk=4, progress=False)
    f = studies.check_failures(mc, res, factor=4, chunk=4)
    batch = mc.build(np.arange(8))
    in_zone = _start_clearance(batch) < batch.obstacle.r
    assert list(np.flatnonzero(in_zone)) == [0, 2, 7]
    np.testing.assert_allclose(f.start_clearance, _start_clearance(batch), rtol=1e-12)
    failed = res.metrics["status"] != 0
    assert failed[in_zone].all() and failed.sum() == 8
    assert list(f.classes[in_zone]) == ["started_in_zone"] * 3
    rest = failed & ~in_zone
    fine_ok = f.fine_status() == 0
    assert list(f.classes[rest & fine_ok]) == ["step_limited"] * int((rest & fine_ok).sum())
    assert list(f.classes[rest & ~fine_ok]) == (["controller_divergence"]
                                                * int((rest & ~fine_ok).sum()))
    assert (rest & fine_ok).any()
    assert np.any(f.fine_status()[in_zone] != 0)  # would be controller_divergence otherwise
    rep = studies.summarize(res.metrics, failures=f)
    assert rep["started_in_zone"] == 3 and rep["failure_classes"]["started_in_zone"] == 3
    assert rep["n_controller_divergence"] == int((rest & ~fine_ok).sum())


@pytest.mark.slow
def test_default_model_starts_every_run_outside_the_zone():
    """Sampling only (no simulation), 2000 draws, the revision-2 circle centre."""
    base = jaxvs.paper_scenario(path=jaxvs.CirclePath(center=np.array([0.5, -0.45])))
    model = studies.default_model()
    batch = model.sample(base, 0, np.arange(2000))
    clearance = _start_clearance(batch)
    assert np.all(clearance >= batch.obstacle.r + studies.START_MARGIN)
    assert not np.any(workspace.started_in_zone(batch))
    # Without the redraw about 40 % of these starts lie in the zone; the others keep their q0.
    free = UncertaintyModel(model.dists).sample(base, 0, np.arange(2000))
    moved = _start_clearance(free) < free.obstacle.r + studies.START_MARGIN
    assert 0.3 < moved.mean() < 0.5
    np.testing.assert_array_equal(batch.q0[~moved], free.q0[~moved])
    for name in ("plant.m1", "obstacle.center", "path.center"):  # only q0 is redrawn
        from jaxvs.studies.uncertainty import get_field
        np.testing.assert_array_equal(get_field(batch, name), get_field(free, name))
    # Keyed: a run's redraw does not depend on the batch it is drawn in.
    part = model.sample(base, 0, np.arange(1500, 1600))
    np.testing.assert_array_equal(part.q0, batch.q0[1500:1600])
    # The path, moved out of the r-zone, stays in reach for all but a few runs (those are
    # classed unreachable if they fail).
    assert np.mean(workspace.reach_margin(batch) < 0) < 0.005
    with pytest.raises(UncertaintyError, match="random q0"):
        UncertaintyModel({"q0": Fixed([0.5, 0.8])}, start_margin=0.0)
    with pytest.raises(UncertaintyError, match="start_margin"):
        UncertaintyModel(model.dists, start_margin=-1.0)
