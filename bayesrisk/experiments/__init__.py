"""Experiment runner: the paper's tables and ablations, generated from code.

``python -m bayesrisk.experiments main --profile laptop|paper [--quick] [--out DIR]``; tables:
``main``, ``tsud``, ``fraction``, ``kernels``, ``cost``, ``bins``, ``bins_tabular``, ``tabular`` (or ``all``).
Each writes ``<out>/<table>.md``, ``.csv`` and ``.json`` (rows, notes, seeds, versions, machine,
wall time); ``main`` also writes ``main_sparsification.png``. See ``docs/baselines.md``.
"""
from .profiles import Profile, get_profile
from .runner import TABLES, run_tables

__all__ = ["Profile", "get_profile", "TABLES", "run_tables"]
