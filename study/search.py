"""The tune stage's searcher: seeded Optuna TPE, persisted, that never runs one configuration twice.

- Persisted: the Optuna study lives in ``optuna.db`` (sqlite) in the study's folder of a local Tune
  storage, named ``<study name>-<the tune stage's Tune folder>`` (``hopper-tune-20250101-120000``: a
  stage run afresh gets a study of its own), so ``optuna-dashboard sqlite:///.../optuna.db`` and
  ``optuna.visualization`` open it during and after the study (for a cloud storage it stays in memory).
- No duplicates: TPE proposes a configuration it already proposed when the space is small (the demo's
  12-configuration space gave the same configuration twice in 6 trials). :class:`DistinctConfigs` asks
  again, telling Optuna the known result of the repeat (or that it was pruned, while that result is not
  in yet). A space of choices no larger than ``num_samples`` is enumerated instead (grid search, no
  searcher), which covers it exactly once.
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Sequence
from typing import Any

from ray.tune.search import Searcher


def config_key(config: dict[str, Any], keys: Sequence[str]) -> str:
    """The identity of a proposal: its swept values, canonical JSON."""
    return json.dumps({k: config.get(k) for k in keys}, sort_keys=True, default=str)


class DistinctConfigs(Searcher):
    """Wraps a searcher so that every trial gets a configuration no earlier trial had.

    A repeated proposal is answered at once with the repeat's known score (or as pruned while that is
    not known) and the inner searcher is asked again, up to ``max_tries`` times; after that the repeat is
    accepted with a warning line (the space is exhausted).
    """

    def __init__(self, inner: Searcher, keys: Sequence[str], max_tries: int = 50) -> None:
        super().__init__(metric=inner.metric, mode=inner.mode)
        self.inner, self.keys, self.max_tries = inner, tuple(keys), max_tries
        self.seen: dict[str, str] = {}  # config key -> the trial that ran it
        self.scores: dict[str, float] = {}  # config key -> its final score
        self.inner_id: dict[str, str] = {}  # our trial id -> the inner searcher's
        self.key_of: dict[str, str] = {}  # our trial id -> config key
        self.repeats_skipped = 0

    def set_search_properties(self, metric: str | None, mode: str | None, config: dict, **spec: Any) -> bool:
        self._metric, self._mode = metric, mode
        return self.inner.set_search_properties(metric, mode, config, **spec)

    def suggest(self, trial_id: str) -> dict | None:
        config = None
        for attempt in range(self.max_tries):
            inner_id = trial_id if attempt == 0 else f"{trial_id}-repeat{attempt}"
            config = self.inner.suggest(inner_id)
            if config is None or config == Searcher.FINISHED:
                return config
            key = config_key(config, self.keys)
            if key not in self.seen:
                break
            self.repeats_skipped += 1
            known = self.scores.get(key)
            self.inner.on_trial_complete(inner_id, result=None if known is None else {self.inner.metric: known})
        else:
            print(f"[tune] the search space is exhausted: proposal {key} runs again")
        self.seen.setdefault(key, trial_id)
        self.inner_id[trial_id], self.key_of[trial_id] = inner_id, key
        return config

    def on_trial_result(self, trial_id: str, result: dict) -> None:
        self.inner.on_trial_result(self.inner_id.get(trial_id, trial_id), result)

    def on_trial_complete(self, trial_id: str, result: dict | None = None, error: bool = False) -> None:
        key = self.key_of.get(trial_id)
        if key is not None and result and result.get(self.inner.metric) is not None:
            self.scores[key] = float(result[self.inner.metric])
        self.inner.on_trial_complete(self.inner_id.get(trial_id, trial_id), result=result, error=error)

    def save(self, checkpoint_path: str) -> None:
        with open(checkpoint_path, "wb") as handle:
            pickle.dump(self.__dict__, handle)

    def restore(self, checkpoint_path: str) -> None:
        with open(checkpoint_path, "rb") as handle:
            self.__dict__.update(pickle.load(handle))
