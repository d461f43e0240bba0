"""The package's structure (issue 30's rooms of one concept), read from the source with
``ast`` (nothing is imported): no module over 600 lines, no module inside the package
importing the package face ``jaxvs/__init__.py``, figures below the studies (no import from
``jaxvs.plots`` into ``jaxvs.studies``, so no circle between them), and no switch on a kind
inside ``jaxvs/model`` and ``jaxvs/sim`` outside the kinds' own modules."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "jaxvs"
MAX_LINES = 600


def _name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_name(p): p for p in sorted(PKG.rglob("*.py"))}
TREES = {m: ast.parse(p.read_text(), str(p)) for m, p in MODULES.items()}


def _package(module: str) -> str:
    """The package a module's relative imports start from."""
    return module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]


def imports(module: str):
    """``[(line, imported module, names or None)]`` of every import in ``module``, at any
    depth (lazy imports in functions included), relative ones resolved."""
    out = []
    for node in ast.walk(TREES[module]):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = _package(module).split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module
            out.append((node.lineno, target, [a.name for a in node.names]))
    return out


def edges():
    """``{(importer, imported module)}`` within the package (``from pkg import sub`` counts
    as an import of ``pkg.sub`` when that is a module)."""
    out = set()
    for m in MODULES:
        for _, target, names in imports(m):
            if not target.startswith("jaxvs"):
                continue
            subs = [f"{target}.{n}" for n in names or () if f"{target}.{n}" in MODULES]
            out.update((m, t) for t in (subs or [target]))
    return out


def _group(module: str) -> str:
    """The first-level package of a module (``jaxvs.plots.paper`` -> ``jaxvs.plots``)."""
    return ".".join(module.split(".")[:2])


def test_the_import_graph_is_read():
    """The scan sees what it should: the package face's own imports and a lazy import inside
    a function (studies.reports writes figures from jaxvs.plots.studies)."""
    e = edges()
    assert ("jaxvs", "jaxvs.sim.rollout") in e
    assert ("jaxvs.studies.reports", "jaxvs.plots.studies") in e
    assert len(MODULES) > 80


def test_no_module_is_over_600_lines():
    long = {m: n for m, p in MODULES.items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_no_module_imports_the_package_face():
    """Inside the package a name is imported from the module that defines it: ``import
    jaxvs``, ``from jaxvs import X`` and ``from .. import X`` reaching ``jaxvs/__init__.py``
    (X not a submodule) are refused, so the face can be reorganised freely."""
    bad = []
    for m in MODULES:
        if m == "jaxvs":
            continue
        for line, target, names in imports(m):
            if target != "jaxvs":
                continue
            face = [n for n in names or ["jaxvs"] if names is None or f"jaxvs.{n}" not in MODULES]
            if face:
                bad.append(f"{MODULES[m].relative_to(ROOT)}:{line} imports {', '.join(face)} "
                           f"from the package face")
    assert not bad, "\n".join(bad)


def test_figures_are_below_the_studies():
    """Report writers (jaxvs.studies, jaxvs.analysis, jaxvs.tuning) import the figures; the
    figures import no study, analysis or tuner module (data come in as arguments), so no
    circle runs between them."""
    up = ("jaxvs.studies", "jaxvs.analysis", "jaxvs.tuning", "jaxvs.cli")
    bad = sorted((a, b) for a, b in edges() if _group(a) == "jaxvs.plots" and _group(b) in up)
    assert not bad, bad
    e = {(_group(a), _group(b)) for a, b in edges()}
    assert ("jaxvs.studies", "jaxvs.plots") in e  # the writers do draw


# The kinds a switch would name and the modules that define them: a kind may test for itself
# in its own module, nowhere else in jaxvs/model and jaxvs/sim. (Checking that a static option
# is of its enum, or that a law is the one a preset builds on, is validation, not a switch.)
KIND_CLASSES = {"Plant": "jaxvs.model.dynamics", "PlanarArm": "jaxvs.model.planar.params",
                "TwoLinkModel": "jaxvs.model.two_link", "PlanarModel": "jaxvs.model.planar.model",
                "CirclePath": "jaxvs.model.target", "LinePath": "jaxvs.model.target",
                "Obstacle": "jaxvs.model.impedance", "Wall": "jaxvs.model.impedance"}
# names whose value is a kind given by its string (``obstacle.kind``, ``sc.controller``)
KIND_NAMES = {"kind", "KIND", "controller", "force_mode", "integrator", "control_update",
              "update"}


def _last(node):
    """The name at the end of ``a.b.c`` or ``c`` (None for other expressions)."""
    return node.attr if isinstance(node, ast.Attribute) else getattr(node, "id", None)


def kind_switches(module: str):
    """``[(line, text)]`` of the switches on a kind in ``module``: ``isinstance(x, K)`` and
    ``type(x) is K`` for a kind class ``K`` not defined in ``module``, ``is_arm(...)`` and
    ``x.kind == "..."``-style comparisons of a kind-valued name with a string."""
    out = []
    for node in ast.walk(TREES[module]):
        if isinstance(node, ast.Call) and _last(node.func) == "isinstance" and len(node.args) == 2:
            classes = node.args[1].elts if isinstance(node.args[1], ast.Tuple) else [node.args[1]]
            named = [_last(c) for c in classes]
            if any(KIND_CLASSES.get(c, module) != module for c in named if c):
                out.append((node.lineno, ast.unparse(node)))
        elif isinstance(node, ast.Call) and _last(node.func) == "is_arm":
            out.append((node.lineno, ast.unparse(node)))
        elif isinstance(node, ast.Compare):
            sides = [node.left, *node.comparators]
            strings = any(isinstance(s, ast.Constant) and isinstance(s.value, str) for s in sides)
            kinds = [s for s in sides if _last(s) in KIND_NAMES
                     and not (isinstance(s, ast.Attribute) and _last(s.value) == "dtype")]
            typed = [s for s in sides if isinstance(s, ast.Call) and _last(s.func) == "type"]
            named = [_last(s) for s in sides if _last(s) in KIND_CLASSES]
            if (strings and kinds) or (typed and any(KIND_CLASSES[c] != module for c in named)):
                out.append((node.lineno, ast.unparse(node)))
    return out


def test_the_scan_finds_kind_switches():
    """The scan recognises the switches it forbids (on a small source of its own)."""
    src = ("def f(sc, plant):\n"
           "    if isinstance(plant, PlanarArm): pass\n"
           "    if sc.obstacle.kind == 'wall': pass\n"
           "    if sc.controller != 'ibvs': pass\n"
           "    if is_arm(plant): pass\n"
           "    if type(plant) is Plant: pass\n"
           "    if isinstance(plant, Arm) and plant.n == 3: pass\n"
           "    if a.dtype.kind == 'f' and isinstance(sc.force_mode, ForceMode): pass\n")
    TREES["jaxvs.sim._probe"], MODULES["jaxvs.sim._probe"] = ast.parse(src), PKG / "sim" / "x.py"
    try:
        assert [line for line, _ in kind_switches("jaxvs.sim._probe")] == [2, 3, 4, 5, 6]
    finally:
        del TREES["jaxvs.sim._probe"], MODULES["jaxvs.sim._probe"]


@pytest.mark.parametrize("package", ["jaxvs.model", "jaxvs.sim"])
def test_no_switch_on_a_kind_in_the_model_and_the_loop(package):
    """jaxvs/model and jaxvs/sim call the kinds' methods (docs/guides/custom_controller.md):
    no ``isinstance(..., PlanarArm)``, ``is_arm(...)``, ``obstacle.kind == "wall"`` or
    ``controller == "ibvs"`` outside the modules that define the kinds."""
    bad = [f"{MODULES[m].relative_to(ROOT)}:{line}: {text}"
           for m in MODULES if m == package or m.startswith(package + ".")
           for line, text in kind_switches(m)]
    assert not bad, "\n".join(bad)


def test_the_old_names_of_the_last_reorganisation_are_gone():
    """jaxvs.arm (now jaxvs.model.planar), jaxvs.model.arm, jaxvs.study_plots (jaxvs.plots.studies),
    jaxvs.theory (jaxvs.analysis.theory) and plots.studies.worst_runs (worst_runs_figure; it
    clashed with jaxvs.studies.worst_runs) are deleted, not kept beside the new ones."""
    import importlib

    import jaxvs
    from jaxvs.plots import studies as study_plots

    for name in ("arm", "study_plots", "theory"):
        assert not hasattr(jaxvs, name), name
    with pytest.raises(ModuleNotFoundError):
        importlib.import_module("jaxvs.model.arm")
    assert not hasattr(study_plots, "worst_runs") and callable(study_plots.worst_runs_figure)
    assert jaxvs.PlanarArm is importlib.import_module("jaxvs.model.planar").PlanarArm
