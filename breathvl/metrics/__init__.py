"""The metrics of SPEC.md ("Metrics") and per-case evaluation of a result folder.

Modules: :mod:`~breathvl.metrics.trajectory_metrics` (ATE, SR-5/SR-10),
:mod:`~breathvl.metrics.branch_metrics` (branch accuracy and macro scores, insertion
depth), :mod:`~breathvl.metrics.landmark_metrics` (F1@β),
:mod:`~breathvl.metrics.evaluate` (a case against its result: metrics.json, tables,
mean ± std over sequences) and :mod:`~breathvl.metrics.summary` (percentile
summaries of latencies). Functions take in-memory values; only
:func:`~breathvl.metrics.evaluate.evaluate_folders` reads case and result folders.

This file imports nothing, so that a light user (the client imports
:mod:`~breathvl.metrics.summary`) does not load scipy or the case readers.
"""
