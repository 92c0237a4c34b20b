"""MLflow layout of a study: the names the runner writes and the analysis reads (defined once).

docs/mlflow.md describes the layout; in short:

- One MLflow experiment per study, named by the search-space file's ``name``.
- One parent run per stage (tag ``role=stage``, ``stage=tune|threshold``), run name = the stage; at the
  end it holds the stage's summary metrics (trials, seed_runs, env_steps, wall_time_s, best_eval_return,
  failed_trials, diverged_seeds) and its status (FINISHED, or FAILED with tag ``error``); the threshold
  stage run also records what its analysis uses (``PARAM_MARGINS``, ``PARAM_ALPHA``, ``PARAM_LOOKS``,
  ``PARAM_KL_ESTIMATE``, ``PARAM_MAX_SEEDS``).
- One nested run per (trial, seed) (tag ``role=trial``; ``mlflow.parentRunId`` = its stage run), named
  for what it is (``threshold p=0.75 seed=3``, ``tune p=0.75 epochs=8 d_model=96 #a1b2c seed=0``), with
  the fully resolved PPOConfig as params (config names; p written as in the tags), tags ``env_id``,
  ``method``, ``subsample_fraction``, ``seed``, ``stage``, ``trial_id``, ``trial_status``, the
  reproducibility record (``repro.*``), and the full history of every metric a row holds with step =
  env_steps, each update once.
- Analysis runs (tag ``role=analysis``), nested under their threshold stage run, hold the report.
"""

from __future__ import annotations

TAG_ROLE = "role"
ROLE_STAGE = "stage"
ROLE_TRIAL = "trial"
ROLE_ANALYSIS = "analysis"

TAG_STAGE = "stage"
STAGE_TUNE = "tune"
STAGE_THRESHOLD = "threshold"
STAGES: tuple[str, ...] = (STAGE_TUNE, STAGE_THRESHOLD)

TAG_ENV = "env_id"
TAG_METHOD = "method"
TAG_P = "subsample_fraction"
TAG_SEED = "seed"
TAG_TRIAL_ID = "trial_id"
TAG_TRIAL_STATUS = "trial_status"
STATUS_COMPLETED = "completed"
"""The seed trained its whole budget."""
STATUS_STOPPED = "stopped"
"""The scheduler (ASHA) stopped the trial early."""
STATUS_DIVERGED = "diverged"
"""A non-finite loss, gradient or metric ended the seed (tags ``diverged_*`` say where)."""
STATUS_FAILED = "failed"
"""The trial's process failed for good (after its retries); tag ``error`` says why."""

TAG_ERROR = "error"
TAG_DIVERGED_METRIC = "diverged_metric"
TAG_DIVERGED_UPDATE = "diverged_update"
TAG_DIVERGED_VALUE = "diverged_value"

TAG_REPRO_COMMAND = "repro.command"
"""The standalone command that reruns the seed: ``python -m trainables.ppo ...``."""
TAG_REPRO_COMMIT = "repro.git_commit"
TAG_REPRO_DIRTY = "repro.git_dirty"
TAG_REPRO_PREFIX = "repro.version."
"""Followed by a package name: its installed version."""

PARAM_MARGINS = "analysis.margins"
"""Param of the threshold stage run: the declared margins it is analysed with (JSON of Margins.to_dict)."""
PARAM_ALPHA = "analysis.alpha"
"""Param of the threshold stage run: the overall error rate alpha."""
PARAM_LOOKS = "analysis.looks"
"""Param of the threshold stage run: the planned looks (seed waves) alpha is split over."""
PARAM_KL_ESTIMATE = "analysis.kl_estimate"
"""Param of the threshold stage run: which logged KL the kl criteria judge (kl_after or kl)."""
PARAM_RETURN_RANGE = "analysis.return_range"
"""Param of the threshold stage run: the study's declared ``"return_range"`` (JSON [low, high]), when it
declares one."""
PARAM_MAX_SEEDS = "analysis.max_seeds"
"""Param of the threshold stage run: the plan's largest seeds per p (seeds-needed figures above it are flagged)."""

TAG_EXTENSIONS = "study.extensions"
"""Tag of a threshold stage run whose seed plan was extended (``python -m study.run FILE --extend``): a JSON
list, one entry per extension, of ``{"after_wave", "seeds", "max_seeds", "looks", "fingerprint"}``: the waves
it had then, the new seed plan and the new plan's fingerprint. The params keep the plan the stage started with
(MLflow params cannot change); the last entry's ``max_seeds`` and ``looks`` are what the analysis uses."""

TAG_SCHEDULE_WAVE = "schedule.wave"
"""Prefix of the threshold stage run's tags recording why each later wave went where it did
(``schedule.wave2``, ...: JSON per environment of the p chosen and their reasons; ``analysis.schedule``)."""

TAG_P_STAR = "p_star"
"""Tag and metric of p* on the analysis run (``p_star_<env>`` when the study has several envs)."""
TAG_BUDGET = "budget_stop"
"""On the threshold stage run: why the stage stopped adding waves at its budget (``threshold.budget``)."""
ANALYSIS_RUN_NAME = "analysis"

TAG_PARENT = "mlflow.parentRunId"  # MLflow's own tag for nested runs
TAG_NOTE = "mlflow.note.content"  # MLflow's own tag for a run's description

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"

TAG_GROUP = "group"
"""Tag of every seed run: the group it is compared in, its p and arm (:func:`group_name`): ``1 vanilla``
(the baseline), ``0.75 subsample`` (the compared arm), ``0.75 steps_matched`` / ``0.75 resampled`` (the
control arms). Grouping by it never mixes arms, where grouping by ``subsample_fraction`` puts a p's
control seeds in its line."""
COMPARED_METHODS: tuple[str, ...] = ("vanilla", "subsample")
"""The compared arm (p = 1 is the baseline)."""
CONTROL_METHODS: tuple[str, ...] = ("steps_matched", "resampled")
"""The threshold stage's control arms, shown beside the compared arm, never its baseline."""


def group_name(p_text: str, method: str) -> str:
    """The :data:`TAG_GROUP` value of a seed run from its ``subsample_fraction`` tag (``f"{p:g}"``) and
    ``method`` tag: the compared arm is ``vanilla`` at p = 1 and ``subsample`` below it; any other method
    is named as itself (``0.75 steps_matched``). String order of the values, descending, is p descending
    (the baseline first), then the arm."""
    if method in COMPARED_METHODS:
        method = "vanilla" if float(p_text) == 1.0 else "subsample"
    return f"{p_text} {method}"


JUDGED_PREFIX = "judged/"
"""Prefix of the per-seed values the threshold report compares, logged on each threshold seed run
(``study.views``); the UI draws them in a chart section of that name."""
JUDGED_FINAL_RETURN = JUDGED_PREFIX + "final return"
"""The seed's final return: the mean of its evaluations in the final window (a diverged seed: the
random-policy return)."""


def judged_key(metric: str, criterion: str) -> str:
    """The metric key of one per-seed value: ``judged/final return`` for ``final_return``, else
    ``judged/<logged metric> <window>`` for a level (``judged/kl_after tail``) and
    ``judged/<logged metric> <window> noise`` for a variability (``judged/entropy learning noise``)."""
    if criterion == "final_return":
        return JUDGED_FINAL_RETURN
    kind, _, window = criterion.partition("_")
    if kind not in ("level", "variability") or not window:
        raise ValueError(f"criterion {criterion!r} is not final_return, level_<window> or variability_<window>")
    return f"{JUDGED_PREFIX}{metric} {window}" + (" noise" if kind == "variability" else "")
