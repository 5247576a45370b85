"""The report: metrics and Wilcoxon tables (:mod:`~safectrl.report.stats`), figures
(:mod:`~safectrl.report.figures`), findings and the HTML / markdown document
(:mod:`~safectrl.report.document`)."""

from safectrl.report.document import (
    BASELINE, PAPER_BASELINES, ReportPaths, cumulative_curve, findings, label,
    learning_curve, per_seed, perturbed_table, runs_root, stars, summary_table,
    wilcoxon_table, write_report,
)

__all__ = ['BASELINE', 'PAPER_BASELINES', 'ReportPaths', 'cumulative_curve', 'findings', 'label', 'learning_curve', 'per_seed', 'perturbed_table', 'runs_root', 'stars', 'summary_table', 'wilcoxon_table', 'write_report']
