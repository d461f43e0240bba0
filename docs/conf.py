"""Sphinx configuration of the jaxvs documentation site (MyST Markdown pages, executed MyST
notebooks, an API reference from the docstrings). Built by ``.ci/run`` with warnings as
errors: ``python -m sphinx -W --keep-going -b html docs docs/_build/html``."""

import os
import sys

sys.path.insert(0, os.path.abspath(".."))

project = "jaxvs"
author = "the jaxvs developers"
copyright = "2026, the jaxvs developers"

extensions = [
    "myst_nb",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store", "**/.ipynb_checkpoints", "jupyter_execute"]
source_suffix = {".md": "myst-nb", ".rst": "restructuredtext"}

myst_enable_extensions = ["dollarmath", "colon_fence", "deflist"]
myst_heading_anchors = 3

# Notebooks are executed at every build (small sizes; a failing cell fails the build).
nb_execution_mode = "force"
nb_execution_timeout = 900
nb_execution_raise_on_error = True
nb_execution_show_tb = True

# The source pages' [docs] links go back to an object's entry under its own module
# (``jaxvs.model.camera.rotate``). Following imported names, viewcode would take the first
# documented name of a module's objects (``jaxvs.Camera``) as the prefix of every link from
# that module's page (``api.html#jaxvs.rotate``, an id that does not exist); so the entries
# ``jaxvs.<name>`` have no [source] link, their module's entries have.
viewcode_follow_imported_members = False

autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": False}
autodoc_member_order = "bysource"
autodoc_typehints = "none"
autosummary_generate = False
napoleon_google_docstring = True
napoleon_numpy_docstring = False
add_module_names = False

html_theme = "furo"
html_title = "jaxvs"
html_static_path = []
