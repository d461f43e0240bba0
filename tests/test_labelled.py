"""Labelled results (jaxvs.studies.labelled, StudyResult.to_xarray): a Monte Carlo study and
gain grids as xarray datasets, with the real xarray and real netCDF files (xarray's scipy
engine), and the scripts' ``results.nc``.

Every study here is of 0.1 s runs of the paper scenario in per-device batches of 8 runs, so
they share one compiled program (the engine's cache)."""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest
import xarray as xr  # the test extra installs it: CI tests the labelled results for real

import jaxvs
from jaxvs import studies
from jaxvs._io import check_out_dir
from jaxvs.sim.batch import broadcast
from jaxvs.studies import labelled
from jaxvs.studies.axes import get_value, set_value

from helpers import ROOT, run_script

DURATION = 0.1
SEED = 3
AXES = {"Lambda": [10.0, 30.0], "K": [100.0, 200.0, 400.0]}


def base():
    return jaxvs.paper_scenario(duration=DURATION)


@pytest.fixture(scope="module")
def mc():
    """8 runs of the default model in chunks of 4, the failures classed without re-runs."""
    study, res = studies.monte_carlo(base(), studies.default_model(base=base()), 8, seed=SEED,
                                     chunk=4, progress=False)
    return study, res, studies.check_failures(study, res, factor=0)


@pytest.fixture(scope="module")
def crossed():
    """A 2 x 3 product grid of Lambda and K crossed with 2 plant samples per point."""
    grid, res = studies.gain_grid(base(), AXES, model=studies.plant_model(base=base()),
                                  mc_runs=2, seed=SEED, chunk=8, progress=False)
    return grid, res


def _equal(a, b):
    return np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)


def _check_variables(ds, res, dims):
    for k, v in res.metrics.items():
        assert ds[k].dims == dims, k
        assert _equal(ds[k].values.reshape(-1), v), k
        assert ds[k].dtype == np.asarray(v).dtype, k
    assert ds["ise"].attrs["units"] == "px^2 s"
    reasons = [jaxvs.describe_status(int(s)) for s in res.metrics["status"]]
    assert ds["reason"].values.reshape(-1).tolist() == reasons
    assert ds["status"].attrs["flag_masks"].tolist() == [int(s) for s in jaxvs.Status]


def _check_attrs(ds, res, kind):
    from importlib.metadata import version

    assert json.loads(ds.attrs["config"]) == res.config
    assert ds.attrs["study"] == kind and ds.attrs["n_runs"] == res.n_runs
    assert ds.attrs["seed"] == SEED
    assert ds.attrs["jaxvs_version"] == jaxvs.__version__
    assert ds.attrs["jax_version"] == jax.__version__
    assert ds.attrs["jaxlib_version"] == version("jaxlib")


@pytest.mark.slow
def test_a_monte_carlo_study_has_a_run_dimension_and_its_samples_as_coordinates(mc):
    study, res, failures = mc
    ds = res.to_xarray(study, failures)
    assert dict(ds.sizes) == {"run": 8}
    labels = study.model.dimension_labels(study.base)
    assert "plant.m2" in labels and "q0[1]" in labels and "theta_hat0[6]" in labels
    assert set(ds.coords) == {"run", *labels}
    assert ds["run"].values.tolist() == list(range(8))
    assert all(ds[k].dims == ("run",) for k in labels)
    _check_variables(ds, res, ("run",))
    assert ds["failure_class"].values.tolist() == failures.classes.tolist()
    assert _equal(ds["start_clearance"], failures.start_clearance)
    assert _equal(ds["reach_margin"], failures.reach_margin)
    assert ds["started_in_zone"].values.tolist() == failures.started_in_zone.tolist()
    _check_attrs(ds, res, "monte_carlo")
    # the runs.csv columns (the same names: a vector's entries as q0[1])
    table = studies.runs_table(res, sorted(study.model.dists), study.build)
    for k in labels:
        assert _equal(ds[k], table[k]), k
    # the tuner's plants of the same seed: the same keyed draws of the plant fields
    plants = studies.plant_batch(study.base, SEED, 8)
    for k in studies.plant_fields():
        assert _equal(ds[k], get_value(plants, k)), k


@pytest.mark.slow
def test_the_coordinates_are_the_runs_that_were_simulated(mc):
    """Runs built from the base and the dataset's coordinates alone give the study's metrics,
    bit for bit: the coordinates hold every sampled value, as it was simulated."""
    study, res, _ = mc
    ds = res.to_xarray(study)
    dims = study.model.dimensions(study.base)

    def build(idx):
        batch = broadcast(study.base, len(idx))
        fields = {}
        for (name, ix), label in zip(dims, study.model.dimension_labels(study.base)):
            shape = np.shape(get_value(study.base, name))
            a = fields.setdefault(name, np.zeros((len(idx), *shape)))
            a[(slice(None), *ix)] = ds[label].values[idx]
        for name, a in fields.items():
            batch = set_value(batch, name, a)
        return batch

    again = studies.run_study(build, 8, chunk=4, progress=False)
    for k, v in res.metrics.items():
        assert _equal(again.metrics[k], v), k


@pytest.mark.slow
def test_a_product_grid_crossed_with_a_sample_has_axis_and_sample_dimensions(crossed):
    grid, res = crossed
    ds = res.to_xarray(grid)
    assert dict(ds.sizes) == {"Lambda": 2, "K": 3, "sample": 2}
    assert ds["Lambda"].values.tolist() == AXES["Lambda"]
    assert ds["K"].values.tolist() == AXES["K"]
    assert ds["sample"].values.tolist() == [0, 1]
    _check_variables(ds, res, ("Lambda", "K", "sample"))
    _check_attrs(ds, res, "gain_grid")
    assert ds.attrs["grid_mode"] == "product" and ds.attrs["mc_runs"] == 2
    # every run's own gains and plant are its labels
    batch = grid.build(np.arange(grid.n_runs))
    run = ds["run"].values
    assert _equal(get_value(batch, "gains.Lambda[0]")[run], np.broadcast_to(
        ds["Lambda"].values[:, None, None], run.shape))
    assert _equal(get_value(batch, "gains.K[1]")[run], np.broadcast_to(
        ds["K"].values[None, :, None], run.shape))
    plants = studies.plant_batch(grid.base, SEED, 2)
    for k in (*studies.plant_fields(), "plant.payload"):
        assert ds[k].dims == ("sample",), k
        assert _equal(get_value(batch, k)[run], np.broadcast_to(ds[k].values, run.shape)), k
        if k != "plant.payload":
            assert _equal(ds[k], get_value(plants, k)), k
    one = ds.sel(Lambda=30.0, K=200.0, sample=1)
    assert int(one["run"]) == (1 * 3 + 1) * 2 + 1
    assert float(one["ise"]) == res.metrics["ise"][int(one["run"])]


@pytest.mark.slow
def test_the_netcdf_file_opens_as_the_same_dataset(mc, crossed, tmp_path):
    for name, (study, res, *failures) in {"mc": mc, "grid": crossed}.items():
        ds = res.to_xarray(study, *failures)
        path = labelled.write_netcdf(ds, tmp_path / f"{name}.nc")
        with xr.open_dataset(path) as back:
            back.load()
        assert back.identical(ds), name
        assert back.sizes == ds.sizes and json.loads(back.attrs["config"]) == res.config
        assert back["ise"].dtype == ds["ise"].dtype
    assert back["plant.m2"].dims == ("sample",)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["grid.nc", "mc.nc"]  # no temp file
    # .nc files are jaxvs's: a folder a study marked as its own may hold them
    (tmp_path / ".jaxvs-folder.json").write_text(json.dumps({"command": "run_study",
                                                             "jaxvs": jaxvs.__version__}))
    check_out_dir(tmp_path)


@pytest.mark.slow
def test_grids_without_a_sample_and_one_at_a_time(tmp_path):
    """A product grid of the nominal scenario has the axes alone (no study needed); a
    one-at-a-time grid has a point dimension with the axes as coordinates along it."""
    grid, res = studies.gain_grid(base(), AXES, chunk=8, progress=False)
    ds = res.to_xarray()
    assert dict(ds.sizes) == {"Lambda": 2, "K": 3}
    assert set(ds.coords) == {"Lambda", "K", "run"}
    _check_variables(ds, res, ("Lambda", "K"))
    assert res.to_xarray(grid).identical(ds)
    grid, res = studies.gain_grid(base(), AXES, mode="one_at_a_time", chunk=8, progress=False)
    ds = res.to_xarray(grid, studies.check_failures(grid, res, factor=0))
    assert dict(ds.sizes) == {"point": 5}
    assert _equal(ds["Lambda"], [10, 30, np.nan, np.nan, np.nan])
    assert _equal(ds["K"], [np.nan, np.nan, 100, 200, 400])
    assert _equal(ds["Lambda"], grid.points["Lambda"]) and _equal(ds["K"], grid.points["K"])
    _check_variables(ds, res, ("point",))


@pytest.mark.slow
def test_bad_arguments_are_named(mc, crossed):
    study, res, failures = mc
    with pytest.raises(jaxvs.StudyError, match=r"to_xarray of a Monte Carlo result needs its "
                                               r"study for the sampled values"):
        res.to_xarray()
    grid, gres = crossed
    with pytest.raises(jaxvs.StudyError, match=r"to_xarray of a grid crossed with a Monte "
                                               r"Carlo sample needs its study"):
        gres.to_xarray()
    other = studies.MonteCarlo(study.base, study.model, SEED + 1)
    with pytest.raises(jaxvs.StudyError, match=r"study is not the study of this result: its "
                                               r"config differs in \['seed'\]"):
        res.to_xarray(other)
    with pytest.raises(jaxvs.StudyError, match=r"config differs in \['axes', 'mc_runs', "
                                               r"'mode', 'study', 'uncertainty'\]"):
        res.to_xarray(grid)
    with pytest.raises(jaxvs.StudyError, match=r"study must be the study of this result .*got "
                                               r"dict"):
        res.to_xarray({"seed": SEED})
    with pytest.raises(jaxvs.StudyError, match=r"failures must be the Failures of this result "
                                               r".* one class per run \(8\), got Failures with "
                                               r"classes of shape \(12,\)"):
        res.to_xarray(study, studies.check_failures(grid, gres, factor=0))
    part = studies.run_study(study.build, 8, chunk=4, max_chunks=0, progress=False)
    with pytest.raises(jaxvs.StudyError, match=r"to_xarray needs a complete study result"):
        part.to_xarray(study)


@pytest.mark.slow
def test_without_xarray_to_xarray_names_the_extra_and_nothing_is_written(mc, tmp_path,
                                                                         monkeypatch):
    study, res, failures = mc
    monkeypatch.setitem(sys.modules, "xarray", None)  # import xarray raises ImportError
    with pytest.raises(ImportError, match=r"labelled results need xarray, an optional extra "
                                          r"of jaxvs: pip install -e '\.\[xarray\]'"):
        res.to_xarray(study)
    assert labelled.write_results(tmp_path, res, study, failures) == (
        None, "results.nc not written: xarray is not installed (pip install -e '.[xarray]')")
    assert list(tmp_path.iterdir()) == []


def test_importing_jaxvs_loads_no_xarray():
    code = ("import sys, jaxvs, jaxvs.studies, jaxvs.studies.labelled, jaxvs.studies.reports\n"
            "print(sorted(m for m in sys.modules if m.startswith(('xarray', 'pandas'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT, timeout=120).stdout
    assert out.strip() == "[]"


SCRIPT = ["--host-devices", "1", "--duration", str(DURATION), "--check-step", "0",
          "--no-progress", "--no-plots"]


def _csv(path):
    lines = path.read_text().splitlines()
    names = lines[0].split(",")
    return {k: [row.split(",")[i] for row in lines[1:]] for i, k in enumerate(names)}


@pytest.mark.slow
def test_the_scripts_write_results_nc_beside_the_csv_files(tmp_path, capsys, monkeypatch):
    """monte_carlo.py and gain_grid.py write results.nc (listed in summary.json) with the
    values of runs.csv; without xarray they say so in one line and write the rest."""
    out = tmp_path / "mc"
    assert run_script("monte_carlo", SCRIPT + ["--runs", "8", "--chunk", "4", "--worst", "0",
                                               "--out", out]) == 0
    assert "results.nc" in json.loads((out / "summary.json").read_text())["files"]
    runs = _csv(out / "runs.csv")
    with xr.open_dataset(out / "results.nc") as ds:
        assert dict(ds.sizes) == {"run": 8}
        for k in ("plant.m2", "q0[1]", "camera.scale", "ise", "t_fail"):
            assert [repr(float(v)) for v in ds[k].values] == runs[k], k
        assert ds["failure_class"].values.tolist() == runs["failure_class"]
        assert json.loads(ds.attrs["config"]) == json.loads(
            (out / "study_config.json").read_text())
    out = tmp_path / "grid"
    argv = SCRIPT + ["--axis", "Lambda=10,30", "--axis", "K=100,200,400", "--mc-runs", "2",
                     "--chunk", "8", "--out", out]
    assert run_script("gain_grid", argv) == 0
    runs = _csv(out / "runs.csv")
    with xr.open_dataset(out / "results.nc") as ds:
        assert dict(ds.sizes) == {"Lambda": 2, "K": 3, "sample": 2}
        flat = ds.stack(r=("Lambda", "K", "sample"))
        assert [str(int(v)) for v in flat["run"].values] == runs["run"]
        assert [repr(float(v)) for v in flat["ise"].values] == runs["ise"]
        assert [repr(float(v)) for v in flat["Lambda"].values] == runs["Lambda"]
    capsys.readouterr()
    monkeypatch.setitem(sys.modules, "xarray", None)
    argv[-1] = out = tmp_path / "grid_without"
    assert run_script("gain_grid", argv) == 0
    assert ("results.nc not written: xarray is not installed (pip install -e '.[xarray]')\n"
            in capsys.readouterr().out)
    assert not (out / "results.nc").exists() and (out / "runs.csv").exists()
