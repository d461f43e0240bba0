"""The API reference (docs/api.md) has a ``jaxvs.<name>`` entry for every name of
``jaxvs.__all__``, and ``__all__`` holds every public name of ``jaxvs``."""

import re
import types
from pathlib import Path

import jaxvs

ROOT = Path(__file__).resolve().parents[1]
ENTRY = re.compile(r"^\.\. (auto\w+|py:\w+|currentmodule)::\s*(\S+)", re.M)


def documented(text):
    """The full names that the reST directives of ``text`` document: ``autoclass`` and the
    other object directives under the ``currentmodule`` in force, modules by their name."""
    names, current = set(), None
    for kind, name in ENTRY.findall(text):
        if kind == "currentmodule":
            current = name
        elif kind in ("automodule", "py:module"):
            names.add(name)
            current = name
        elif "." in name or current is None:
            names.add(name)
        else:
            names.add(f"{current}.{name}")
    return names


def test_documented_reads_the_directives():
    text = ("```{eval-rst}\n.. currentmodule:: jaxvs\n```\n```{eval-rst}\n"
            ".. autoclass:: Scenario\n   :members: n_steps\n.. autofunction:: simulate\n"
            ".. py:module:: jaxvs.camera\n\n   text\n\n.. currentmodule:: jaxvs\n"
            ".. autoexception:: ScenarioError\n.. automodule:: jaxvs.model.arm\n```\n")
    assert documented(text) == {"jaxvs.Scenario", "jaxvs.simulate", "jaxvs.camera",
                                "jaxvs.ScenarioError", "jaxvs.model.arm"}


def test_every_name_of_all_has_an_api_entry():
    have = documented((ROOT / "docs" / "api.md").read_text())
    missing = [n for n in jaxvs.__all__ if f"jaxvs.{n}" not in have]
    assert not missing, f"docs/api.md has no jaxvs.<name> entry for {missing}"


def test_all_holds_every_public_name():
    """Every name of ``__all__`` resolves, once; every public attribute of ``jaxvs`` but its
    modules and every lazily loaded name and module is in ``__all__``
    (a module is in it by choice: ``jaxvs.errors``, bound by the import of its classes, and
    ``jaxvs.presets`` are not)."""
    names = jaxvs.__all__
    assert len(set(names)) == len(names)
    for n in names:
        getattr(jaxvs, n)
    is_module = lambda n: isinstance(getattr(jaxvs, n), types.ModuleType)  # noqa: E731
    public = {n for n in dir(jaxvs) if not n.startswith("_") and not is_module(n)}
    assert public == {n for n in names if not is_module(n)}
    assert set(jaxvs._LAZY_NAMES) <= set(names)
    assert set(jaxvs._LAZY_MODULES) <= set(names)
