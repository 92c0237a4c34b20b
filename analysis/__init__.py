"""The threshold analysis: from a study's threshold-stage runs to p* per environment, with its evidence.

One job per module (docs/analysis.md has the method, docs/architecture.md the layers):

- :mod:`analysis.model`: the shapes (runs, histories, verdicts, results) and constants;
- :mod:`analysis.margins`: the declared margins and the per-environment facts they need;
- :mod:`analysis.statistics`: intervals, the three-way decision, p-values, Holm, power, seeds needed;
- :mod:`analysis.criteria`: per-seed reductions and the judgement of one criterion;
- :mod:`analysis.walk`: every criterion of an environment, the all-metric and per-metric walks, p_different;
- :mod:`analysis.summary`: summary.json;
- :mod:`analysis.loader`: reading threshold runs and analysis settings from MLflow;
- :mod:`analysis.plots`: the curves and verdict-grid figures;
- :mod:`analysis.report`: report.md, the analysis MLflow run, ``python -m study.report``.

The first six are pure (numpy, scipy); only loader and report touch MLflow.
"""

from analysis.criteria import CriterionSpec, Sample, final_return, judge, variability, window_values
from analysis.margins import ENV_FACTS, EnvFacts, MarginError, Margins, env_facts
from analysis.model import (
    BASELINE_P, DEFAULT_ALPHA, DEFAULT_KL_ESTIMATE, KL_ESTIMATES, MIN_SEEDS, PAPER_P_STAR, POWER, SEEDS_CAP,
    CriterionResult, EnvResult,
    Harm, History, MetricVerdict, MetricWalk, RunKey, SeedRun, SeedsNeeded, Span, ThresholdAnalysis, ThresholdError,
    ThresholdWarning, Verdict, Windows, combine,
)
from analysis.statistics import (
    criterion_power, decide, difference_interval, holm, ratio_interval, seeds_needed,
)
from analysis.walk import analyse, open_p

__all__ = [
    "BASELINE_P", "DEFAULT_ALPHA", "DEFAULT_KL_ESTIMATE", "ENV_FACTS", "KL_ESTIMATES", "MIN_SEEDS", "PAPER_P_STAR", "POWER", "SEEDS_CAP",
    "CriterionResult", "CriterionSpec", "EnvFacts", "EnvResult", "Harm", "History", "MarginError", "Margins",
    "MetricVerdict", "MetricWalk", "RunKey", "Sample", "SeedRun", "SeedsNeeded", "Span", "ThresholdAnalysis",
    "ThresholdError", "ThresholdWarning", "Verdict", "Windows", "analyse", "combine", "criterion_power", "decide",
    "difference_interval", "env_facts", "final_return", "holm", "judge", "open_p", "ratio_interval",
    "seeds_needed", "variability", "window_values",
]
