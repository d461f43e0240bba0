"""The package version (one definition: ``jaxvs.__version__``, the result files' ``version``)."""

__version__ = "0.1.0"
