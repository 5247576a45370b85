"""The report: the paper's claims judged (:mod:`~safectrl.report.claims`), metrics and rank-sum
tables (:mod:`~safectrl.report.stats`), interval estimates (:mod:`~safectrl.report.robust`),
figures (:mod:`~safectrl.report.figures`), and the HTML / markdown document
(:mod:`~safectrl.report.document`) written from the runs :mod:`~safectrl.report.inputs` reads."""

from safectrl.report.document import ReportPaths, findings, write_input, write_report
from safectrl.report.figures import cumulative_curve, learning_curve
from safectrl.report.inputs import runs_root
from safectrl.report.methods import BASELINE, label
from safectrl.report.stats import per_seed, perturbed_table, stars, summary_table, wilcoxon_table

__all__ = ['BASELINE', 'ReportPaths', 'cumulative_curve', 'findings', 'label', 'learning_curve', 'per_seed',
           'perturbed_table', 'runs_root', 'stars', 'summary_table', 'wilcoxon_table', 'write_input', 'write_report']
