"""The ``breathvl eval`` and ``breathvl report`` commands."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_commands(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    ev = sub.add_parser(
        "eval", help="metrics of a result folder against its case (ATE, SR, branch, landmarks)",
        description="Print the metrics table and write metrics.json (into --out, default the "
                    "result folder); with --report also write report.html there.")
    ev.add_argument("--case", type=Path, required=True, help="case folder (ground truth)")
    ev.add_argument("--result", type=Path, required=True,
                    help="result folder (poses.tum, frames.jsonl)")
    ev.add_argument("--out", type=Path, default=None,
                    help="folder for metrics.json (and report.html); default the result folder")
    ev.add_argument("--report", action="store_true", help="also write report.html")
    ev.set_defaults(func=_cmd_eval)

    rep = sub.add_parser(
        "report", help="HTML report of a case (ground truth only) or of a result",
        description="Write a self-contained HTML page: trajectory over the airway, errors, "
                    "branch and degradation timelines, sample frames.")
    rep.add_argument("--case", type=Path, required=True, help="case folder")
    rep.add_argument("--result", type=Path, default=None,
                     help="result folder; without it the page shows the ground truth only")
    rep.add_argument("--out", type=Path, required=True, help="output .html file")
    rep.set_defaults(func=_cmd_report)


def _cmd_eval(args: argparse.Namespace) -> int:
    from breathvl.metrics.evaluate import evaluate_folders, format_metrics_table

    metrics = evaluate_folders(args.case, args.result, args.out)
    out = args.out if args.out is not None else args.result
    print(format_metrics_table(metrics))
    print(f"metrics -> {out / 'metrics.json'}")
    if args.report:
        from breathvl.evaluation.report import write_folder_report

        path = write_folder_report(args.case, args.result, out / "report.html", metrics)
        print(f"report -> {path}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from breathvl.evaluation.report import write_folder_report

    path = write_folder_report(args.case, args.result, args.out)
    print(f"report -> {path}")
    return 0

