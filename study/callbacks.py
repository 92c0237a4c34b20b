"""The study's Tune callbacks: MLflow logging of every seed from the driver, and checkpoint pruning.

All of the logger's MLflow work is ``study.tracking.SeedRunLogger``; this module only makes it a Tune
callback, so that ``study.tracking`` itself needs no Ray.
"""

from __future__ import annotations

import time
from typing import Any

from ray import tune

from study.tracking import SeedRunLogger


class MlflowTrialLogger(SeedRunLogger, tune.Callback):
    """``SeedRunLogger`` as a Tune callback (its ``on_trial_*`` methods are Tune's hooks)."""


class CheckpointPruner(tune.Callback):
    """Deletes a trial's old checkpoints only once no saved experiment state can still point to them.

    Why not Tune's own ``CheckpointConfig(num_to_keep=K)``: Tune deletes the oldest checkpoint at once
    when a new one is registered, but saves the experiment state (which names each trial's latest
    checkpoint) only every 10 s or more, or right after. A driver killed in between leaves a state that
    names a deleted checkpoint, and ``--resume`` then fails that trial for good ("Could not recover from
    checkpoint as it does not exist on storage anymore"), which tests/test_study_reliability.py hit with
    fast CartPole trials. So Tune keeps every checkpoint (``num_to_keep=None``) and this callback deletes
    a checkpoint once ``keep`` newer ones exist and the next newer one was registered at least
    ``settle_s`` seconds ago: by then Tune has saved an experiment state naming that newer one or a
    later one (it saves at least every max(10 s, 19 x the time a save takes)).

    A driver that dies leaves the checkpoints of the last ``settle_s`` seconds on the storage; the
    resumed driver prunes only the checkpoints it registers itself.
    """

    def __init__(self, keep: int = 2, settle_s: float = 120.0) -> None:
        self.keep, self.settle_s = keep, settle_s
        self._registered: dict[str, list[tuple[float, Any]]] = {}

    def on_checkpoint(self, iteration: int, trials: list, trial: Any, checkpoint: Any, **info: Any) -> None:
        now = time.monotonic()
        registered = self._registered.setdefault(trial.trial_id, [])
        registered.append((now, checkpoint))
        while len(registered) > self.keep and now - registered[1][0] >= self.settle_s:
            _, old = registered.pop(0)
            try:
                old.filesystem.delete_dir(old.path)
            except OSError:
                pass  # already gone (e.g. deleted by hand): nothing to free

    def __getstate__(self) -> dict[str, Any]:
        # Tune pickles its callbacks with the experiment; checkpoints registered in this session are this
        # session's to prune, so a restored driver starts with none.
        return {"keep": self.keep, "settle_s": self.settle_s, "_registered": {}}
