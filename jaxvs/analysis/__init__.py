"""Analysis of runs: the paper's Section 5 argument checked numerically (``theory``,
docs/model.md §9, §13) and which uncertainty matters (``sensitivity``: space-filling designs,
Sobol indices, gradient importance, failure drivers)."""
