"""Figures (matplotlib, loaded on first use): the paper's (``paper``), of studies
(``studies``), of the Section 5 checks (``theory``), of the controller comparison
(``compare``), of the camera study (``camera``), of the sensitivity analysis
(``sensitivity``) and of the tuners (``tuning``).

Every figure is a ``matplotlib.figure.Figure`` made by :func:`figure`, without pyplot (no
backend choice, no global figure list: nothing to close); save it with
:func:`jaxvs._io.savefig` (atomic). Importing this package loads no matplotlib.
"""


def figure(**kwargs):
    """A ``matplotlib.figure.Figure(**kwargs)`` (matplotlib imported here, on first use)."""
    from matplotlib.figure import Figure

    return Figure(**kwargs)
