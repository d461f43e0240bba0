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


def test_the_docs_name_what_the_package_has():
    """The error classes that the getting-started page lists are importable from ``jaxvs``,
    and the tuning guide's example says what ``TuneResult.gains`` holds: every gain's
    diagonal (with shared=True one tuned scalar, on every entry)."""
    import re

    import jaxvs
    from jaxvs.tuning import parametrize

    text = (ROOT / "docs" / "getting_started.md").read_text()
    listed = re.search(r"`jaxvs\.JaxvsError` and its subclasses \(([^)]*)\)", text).group(1)
    names = re.findall(r"`(\w+)`", listed)
    assert "TheoryError" in names
    for name in names:
        assert issubclass(getattr(jaxvs, name), jaxvs.JaxvsError), name
    p = parametrize("Lambda,K,Kk", shared=True)
    gains = p.gains_dict(p.init)
    assert p.size == 3 and all(len(v) == 2 and v[0] == v[1] for v in gains.values())
    guide = (ROOT / "docs" / "guides" / "tuning.md").read_text()
    line = next(ln for ln in guide.splitlines() if ln.startswith("print(result.gains)"))
    assert "diagonal" in line and "one scalar per gain" not in line
