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
- Safe after a kill: Optuna's storage is written at once (a trial's ``tell``), Tune's experiment state
  only every 10 s or more, so a killed driver can leave Optuna holding a trial as finished that Tune's
  saved state still has running. Every Optuna trial carries its Tune trial id (user attr
  ``tune_trial_id``); before Tune restores the tune stage, :func:`reconcile_with_tune` makes Tune's
  saved state say "terminated" for every trial Optuna holds as finished (with the trial's last result,
  so it is neither re-run nor told again) and marks failed the Optuna trials that Tune's saved state
  never saw (asked after the last save: Tune proposes them afresh). :class:`DistinctConfigs` never
  forwards a result or a completion to an Optuna trial that is already finished in the storage.
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Sequence
from pathlib import Path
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
        ot_trial = self._ot_trial(inner_id)
        if ot_trial is not None:  # the Tune trial id in Optuna's storage: what reconcile_with_tune reads
            ot_trial.set_user_attr(TUNE_TRIAL_ID, trial_id)
        return config

    def _ot_trial(self, inner_id: str) -> Any:
        """The inner Optuna searcher's trial object of ``inner_id`` (None for another searcher)."""
        trials = getattr(self.inner, "_ot_trials", None)
        return None if trials is None else trials.get(inner_id)

    def _forwardable(self, trial_id: str) -> bool:
        """False when the inner Optuna searcher does not know the trial (a searcher state saved before
        it was proposed) or its storage holds it as finished (told before a kill): telling or reporting
        to a finished Optuna trial raises UpdateFinishedTrialError."""
        trials = getattr(self.inner, "_ot_trials", None)
        if trials is None:
            return True  # not Optuna: the inner searcher keeps its own state
        inner_id = self.inner_id.get(trial_id, trial_id)
        study = getattr(self.inner, "_ot_study", None)
        ot_trial = trials.get(inner_id)
        if ot_trial is None and study is not None:
            # The searcher state was saved before Tune's (a kill between the two files): find the trial
            # in the storage by its Tune trial id and attach it again.
            import optuna

            for frozen in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
                if frozen.user_attrs.get(TUNE_TRIAL_ID) == trial_id:
                    ot_trial = trials[inner_id] = optuna.trial.Trial(study, frozen._trial_id)
        if ot_trial is None:
            return False
        try:
            return not study._storage.get_trial(ot_trial._trial_id).state.is_finished()
        except (AttributeError, KeyError):
            return True

    def on_trial_result(self, trial_id: str, result: dict) -> None:
        if self._forwardable(trial_id):
            self.inner.on_trial_result(self.inner_id.get(trial_id, trial_id), result)

    def on_trial_complete(self, trial_id: str, result: dict | None = None, error: bool = False) -> None:
        key = self.key_of.get(trial_id)
        if key is not None and result and result.get(self.inner.metric) is not None:
            self.scores[key] = float(result[self.inner.metric])
        if self._forwardable(trial_id):
            self.inner.on_trial_complete(self.inner_id.get(trial_id, trial_id), result=result, error=error)

    def save(self, checkpoint_path: str) -> None:
        with open(checkpoint_path, "wb") as handle:
            pickle.dump(self.__dict__, handle)

    def restore(self, checkpoint_path: str) -> None:
        with open(checkpoint_path, "rb") as handle:
            self.__dict__.update(pickle.load(handle))


TUNE_TRIAL_ID = "tune_trial_id"
"""User attr of every Optuna trial a study proposes: the Tune trial id it runs as."""


def newest_experiment_state(experiment_path: str | Path) -> Path | None:
    """The experiment state file Tune restores from (Tune's own rule: the greatest name)."""
    states = sorted(Path(experiment_path).glob("experiment_state-*.json"))
    return states[-1] if states else None


def last_result(trial_dir: Path) -> dict[str, Any]:
    """The trial's last result as Tune's JSON logger wrote it (``result.json``, one line a result)."""
    path = trial_dir / "result.json"
    if not path.exists():
        return {}
    last: dict[str, Any] = {}
    for line in path.read_text().splitlines():
        try:
            last = json.loads(line)
        except ValueError:
            break  # a line cut short by the kill
    return last


def _newest_rows(trial_dir: Path) -> list[dict[str, float]]:
    """The first seed's rows in the trial's newest readable checkpoint (empty when it has none)."""
    from study.tracking import newest_checkpoint_rows

    rows = newest_checkpoint_rows(trial_dir)
    return list(rows[0]) if rows else []


def reconcile_with_tune(experiment_path: str, storage: Any, study_name: str, metric: str) -> list[str]:
    """Make a killed tune stage's saved Tune state and its persisted Optuna study agree, before Tune
    restores it; returns a line per trial it changed.

    - A trial Optuna holds as finished (told) but Tune's saved state has pending or running: the state
      says "terminated", with the trial's last result (the saved one, or ``result.json`` where it is on
      the storage, env steps from its newest checkpoint, its score Optuna's value),
      so Tune neither runs it again nor tells Optuna again. Its MLflow rows and seed-run status are
      completed afterwards from its newest checkpoint (``study.tracking.reconcile``).
    - A running Optuna trial that Tune's saved state does not have (proposed after the last save): told
      failed; Tune proposes that trial again and Optuna asks a new one for it.
    """
    import optuna

    path = newest_experiment_state(experiment_path)
    if path is None or storage is None:
        return []
    try:
        study = optuna.load_study(study_name=study_name, storage=storage)
    except KeyError:
        return []
    data = json.loads(path.read_text())
    finished: dict[str, Any] = {}
    for t in study.get_trials(deepcopy=False):
        tune_id = t.user_attrs.get(TUNE_TRIAL_ID)
        if tune_id is not None and t.state.is_finished() and t.state != optuna.trial.TrialState.FAIL:
            finished[tune_id] = t
    notes: list[str] = []
    known: set[str] = set()
    for entry in data.get("trial_data", []):
        trial_state, metadata = json.loads(entry[0]), json.loads(entry[1])
        tune_id = trial_state.get("trial_id")
        known.add(tune_id)
        ot_trial = finished.get(tune_id)
        if ot_trial is None or trial_state.get("status") in ("TERMINATED", "ERROR"):
            continue
        result = {**(metadata.get("last_result") or {}), **last_result(Path(experiment_path) / tune_id)}
        rows = _newest_rows(Path(experiment_path) / tune_id)
        if rows:  # the results after the last saved state may not be on the storage yet; its checkpoint is
            result["env_steps"] = max(float(result.get("env_steps", 0.0)), float(rows[-1]["env_steps"]))
        if ot_trial.value is not None:
            result[metric] = ot_trial.value
            result.setdefault("eval_return", ot_trial.value)
        result.setdefault("config", trial_state.get("config"))  # a Result's config is its last result's
        result.update(done=True, trial_id=tune_id)
        trial_state["status"] = "TERMINATED"
        metadata["last_result"] = result
        entry[0], entry[1] = json.dumps(trial_state, indent=2), json.dumps(metadata, indent=2)
        notes.append(f"trial {tune_id} had finished in Optuna (trial #{ot_trial.number}, "
                     f"{ot_trial.state.name.lower()}) after Tune's last saved state: kept as finished")
    if notes:
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(data))
        tmp.replace(path)
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        tune_id = t.user_attrs.get(TUNE_TRIAL_ID)
        if tune_id not in known:
            study.tell(t.number, state=optuna.trial.TrialState.FAIL)
            notes.append(f"Optuna trial #{t.number} (Tune trial {tune_id or 'not yet named'}) was proposed after "
                         "Tune's last saved state: marked failed, Tune proposes it again")
    return notes
