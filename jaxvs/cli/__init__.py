"""Command line: ``jaxvs paper --out DIR`` (:mod:`jaxvs.cli.paper`)."""

from .paper import build_parser as build_parser
from .paper import main as main
