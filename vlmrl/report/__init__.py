"""Reports over training runs: the paper's tables (mean ± std over seeds), IQM with bootstrap CIs
(rliable), learning curves and reward traces, linked from one index.md (`vlmrl report`, docs/reports.md).

`prepare(inputs, out, ...)` checks everything and writes nothing; `write(plan)` writes the report.
"""

from vlmrl.report.build import Plan, check_output, prepare, write

__all__ = ["Plan", "check_output", "prepare", "write"]
