"""Figures (matplotlib, loaded on first use): the paper's (``paper``), of studies
(``studies``), of the Section 5 checks (``theory``) and of the controller comparison
(``compare``)."""
