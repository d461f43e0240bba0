"""Command line: ``jaxvs paper --out DIR`` (:mod:`jaxvs.cli.paper`), and what the scripts of
``sweeps/`` share (:mod:`jaxvs.cli.args`: the parser preamble, common options, checks, start
and exit codes)."""

from .paper import build_parser as build_parser
from .paper import main as main
