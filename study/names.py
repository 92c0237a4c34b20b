"""MLflow layout of a study: the names the runner writes and the analysis reads (defined once).

- One MLflow experiment per study, named by the search-space file's ``name``.
- One parent run per stage (tag ``role=stage``, ``stage=tune|threshold``, ``tune_path`` = its Tune
  experiment folder), run name = the stage.
- One nested run per trial (tag ``role=trial``; ``mlflow.parentRunId`` = its stage run), with the fully
  resolved PPOConfig as params (config names), tags ``env_id``, ``method``, ``subsample_fraction``,
  ``seed``, ``stage``, ``trial_id`` and ``trial_status`` (``completed`` or ``stopped`` by the scheduler),
  and the full history of every metric in ``trainables.ppo.metrics.METRIC_NAMES`` with step = env_steps.
- Analysis runs (tag ``role=analysis``) hold the report's PNG and Markdown files as artifacts.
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
STATUS_STOPPED = "stopped"

TAG_TUNE_PATH = "tune_path"  # on a stage run: its Tune experiment folder (for --resume)

TAG_PARENT = "mlflow.parentRunId"  # MLflow's own tag for nested runs

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"
