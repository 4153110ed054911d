"""Harnesses above the tracker: the benchmark (:mod:`~breathvl.evaluation.bench`),
the perception evaluation (:mod:`~breathvl.evaluation.perception`) and the HTML
reports (:mod:`~breathvl.evaluation.report`).

The metrics themselves (SPEC.md, "Metrics") and the per-case evaluation live in
:mod:`breathvl.metrics`, below perception, so that tracking and every harness can
use them.
"""

from breathvl.evaluation.report import write_case_report, write_report

__all__ = ["write_case_report", "write_report"]
