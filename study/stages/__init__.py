"""The two stages of a study on Ray Tune: what each runs, how it resumes, what it leaves behind.

- **tune** (``study.stages.tune``): ASHA (time attribute env_steps) stops weak configurations while
  seeded Optuna TPE proposes them (``study.search``); every trial trains ``seeds_per_trial`` seeds and
  is ranked by their mean eval_return (``score``: -inf once a seed diverges). It leaves the best settings
  per p in the state file and ``best_config.json``, and the Optuna study for optuna-dashboard.
- **threshold** (``study.stages.threshold``): every p of the grid with the same settings (module
  ``study.spec``: ``settings``), in trials of ``seeds_per_trial`` seeds, full budget, no early stopping;
  seeds come in waves where the answer is still open. Then the threshold report.

Each Tune run (the tune stage, each threshold wave) has its own folder under the study's folder in the
Tune storage, recorded in the study state file (``study.state``) with the stage's fingerprint; resuming
reads that file. A trial whose process dies is retried from its last checkpoint (``max_failures``
times); one that still fails is marked failed, named, and left out; the stage is then "failed" and
``--resume`` retries it. With the Tune storage gone, ``--resume`` rebuilds the state from MLflow
(``study.stages.recovery``).

What both stages share (``Context``, one Tune run, the stage run in MLflow) is in
``study.stages.common``; each module imports only those before it: common, recovery, then tune and
threshold. This package re-exports the names its callers used before the split (and ``_stage_run``, which
the unit tests call).
"""

from study.stages.common import (MAX_CHECKPOINTS_PER_TRIAL, Context, PlanChanged, StageOutcome, StudyInterrupted,
                                 _stage_run, cell_name, check_resumable, checkpoint_every, failed_trials,  # noqa: F401 (_stage_run)
                                 result_configs, seed_groups, stage_intervals, trial_cell, tune_seeds)
from study.stages.recovery import (RecoveredResult, end_if_running, missing_threshold_trials, recover_state,
                                   recovered_tune_trials, seed_run_complete)
from study.stages.threshold import (open_p_after_waves, print_final_returns, run_threshold, sum_summaries,
                                    threshold_params, threshold_plan)
from study.stages.tune import (COST_KEYS, best_per_p, config_cost, costly_first, enumerates, optuna_plots,
                               random_search, run_tune, tune_plan, tune_trials, write_best_config)

__all__ = [
    "COST_KEYS", "MAX_CHECKPOINTS_PER_TRIAL", "Context", "PlanChanged", "RecoveredResult", "StageOutcome",
    "StudyInterrupted", "best_per_p", "cell_name", "check_resumable", "checkpoint_every",
    "config_cost", "costly_first", "end_if_running", "enumerates", "failed_trials", "missing_threshold_trials",
    "open_p_after_waves", "optuna_plots", "print_final_returns", "random_search", "recover_state",
    "recovered_tune_trials", "result_configs", "run_threshold", "run_tune", "seed_groups", "seed_run_complete",
    "stage_intervals", "sum_summaries", "threshold_params", "threshold_plan", "trial_cell", "tune_plan",
    "tune_seeds", "tune_trials", "write_best_config",
]
