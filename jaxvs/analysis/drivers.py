"""Which quantities separate failed from healthy runs of a study (the third analysis of
:mod:`jaxvs.analysis.sensitivity`): the two-sample Kolmogorov–Smirnov statistic of each
quantity between the failed and the healthy runs."""

from __future__ import annotations

import numpy as np


def failure_drivers(x, failed, labels, *, min_runs=3):
    """Quantities that separate failed from healthy runs: the two-sample Kolmogorov–Smirnov
    statistic of each quantity's values (``scipy.stats.ks_2samp``), sorted from the
    strongest. ``x`` (n, D), ``failed`` (n,) bool. Returns ``{"failed", "healthy",
    "drivers": [{"quantity", "ks", "p_value", "median_failed", "median_healthy"}, …]}``;
    ``drivers`` is None with fewer than ``min_runs`` failed or healthy runs."""
    from scipy.stats import ks_2samp

    x = np.asarray(x, np.float64)
    failed = np.asarray(failed, bool)
    nf, nh = int(failed.sum()), int((~failed).sum())
    out = {"failed": nf, "healthy": nh, "drivers": None}
    if nf < min_runs or nh < min_runs:
        return out
    rows = []
    for j, q in enumerate(labels):
        a, b = x[failed, j], x[~failed, j]
        r = ks_2samp(a, b)
        rows.append({"quantity": q, "ks": float(r.statistic), "p_value": float(r.pvalue),
                     "median_failed": float(np.median(a)), "median_healthy": float(np.median(b))})
    out["drivers"] = sorted(rows, key=lambda r: (-r["ks"], r["p_value"]))
    return out
