"""Analysis of runs: the paper's Section 5 argument checked numerically (``theory``,
docs/model.md §9, §13, with the bound of eq. 26–30 in ``bounds`` and the extremes of the
inertia matrix in ``inertia``; over a plant sample and a gain sweep with its statistics:
``theory_study``) and which uncertainty matters (``sensitivity``: space-filling designs,
Sobol indices, gradient importance, failure drivers; the study of both presets:
``sensitivity_study``)."""
