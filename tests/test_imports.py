"""``import jaxvs`` has no side effects: no plotting, optimiser or progress-bar library is
loaded (they load with the functions that use them)."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_import_jaxvs_loads_no_matplotlib_optax_tqdm():
    code = ("import sys, jaxvs\n"
            "print(sorted(m for m in sys.modules if m.startswith(('matplotlib', 'optax', "
            "'tqdm'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT, timeout=120).stdout
    assert out.strip() == "[]"


def test_lazy_names_resolve():
    code = ("import jaxvs\n"
            "from jaxvs import studies, tuning\n"
            "assert jaxvs.monte_carlo is studies.monte_carlo\n"
            "assert jaxvs.plant_batch is tuning.plant_batch is studies.plant_batch\n"
            "assert jaxvs.tune is tuning.tune and jaxvs.StudyError is studies.StudyError\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=120)
