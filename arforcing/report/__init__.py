"""Self-contained HTML reports of evaluation runs (`arforcing report RUN_DIR... --out report.html`).

    from arforcing.report import write_report
    write_report(["runs/a/eval", "runs/b/eval"], "report.html", labels=["parallel", "ar_forcing"])
"""

from arforcing.report.html import RunData, build_report, load_run, write_report

__all__ = ["RunData", "build_report", "load_run", "write_report"]
