"""``progress=False`` shows no bar and imports no ``tqdm``: imported in a Jupyter kernel
without ipywidgets, ``tqdm.auto`` warns "IProgress not found" at once (the warning the
executed notebooks of the documentation showed), whether or not a bar is then shown."""

import re
import sys
import types
from pathlib import Path

import numpy as np
import pytest

import jaxvs
from jaxvs import _progress

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def no_tqdm(monkeypatch):
    """``tqdm.auto`` replaced by a module that fails the test when a name is taken from it."""
    def refuse(name):
        if name.startswith("__"):  # what the import machinery looks up (__path__)
            raise AttributeError(name)
        raise AssertionError(f"tqdm.auto.{name} used with progress=False")

    fake = types.ModuleType("tqdm.auto")
    fake.__getattr__ = refuse
    monkeypatch.setitem(sys.modules, "tqdm.auto", fake)


def test_hidden_bar_does_what_a_bar_does_without_tqdm(no_tqdm):
    with _progress.bar(total=3, show=False) as b:
        b.update(2)
        b.set_postfix(loss=1.0)
    assert list(_progress.bar(range(3), show=False, desc="x")) == [0, 1, 2]
    with pytest.raises(AssertionError, match="tqdm.auto.tqdm"):
        _progress.bar(range(3), show=True)


def test_no_module_imports_tqdm_for_a_hidden_bar():
    """Bars are made by ``jaxvs._progress.bar`` alone; the one other import of tqdm writes
    the tuning log lines that are asked for (``progress_log`` without ``quiet``)."""
    users = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "jaxvs").rglob("*.py")
                   if re.search(r"^\s*from tqdm|^\s*import tqdm", p.read_text(), re.M))
    assert users == ["jaxvs/_progress.py", "jaxvs/tuning/report.py"]


@pytest.mark.slow
def test_a_study_without_progress_takes_nothing_from_tqdm(no_tqdm):
    sc = jaxvs.paper_scenario(duration=0.05)
    model = jaxvs.UncertaintyModel({"plant.m1": jaxvs.Uniform(10)})
    _, res = jaxvs.monte_carlo(sc, model, 2, seed=0, chunk=2, progress=False)
    assert np.all(res.metrics["status"] == 0)
