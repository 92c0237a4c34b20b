"""The Tune callback that logs every seed of every trial to MLflow from the driver.

All of its MLflow work is ``study.tracking.SeedRunLogger``; this module only makes it a Tune callback,
so that ``study.tracking`` itself needs no Ray.
"""

from __future__ import annotations

from ray import tune

from study.tracking import SeedRunLogger


class MlflowTrialLogger(SeedRunLogger, tune.Callback):
    """``SeedRunLogger`` as a Tune callback (its ``on_trial_*`` methods are Tune's hooks)."""
