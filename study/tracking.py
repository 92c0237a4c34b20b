"""Every MLflow read and write of a study: the tracking-URI rule, experiments, stage runs, the seed runs
of every trial (logged from the driver), reconciliation from checkpoints, and the queries and analysis
run of the threshold report. Ray-free: the Tune callback that drives :class:`SeedRunLogger` is the
one-line adapter ``study.callbacks.MlflowTrialLogger``. The layout is in ``records/names.py`` and
docs/mlflow.md.

Logging happens only in the driver (one writer for sqlite) and is batched: rows are buffered and sent
with ``MlflowClient.log_batch`` (at most 1000 metrics a call, whole rows only, so a row is written in
one transaction or not at all), not one call per metric. Batches are written by a background thread of
the driver: Tune hands a trial its next iteration only after the driver has run every callback on its
last result, so a synchronous write (about 50 ms for a 1000-metric batch on sqlite here) would stall a
running trial.

Nothing is lost or doubled, whatever kills the driver: each run knows which env_steps it holds (read
from MLflow when a resumed study first meets the run) and writes a row only if its step is new; a
trial restored from a checkpoint repeats every row the checkpoint holds (``trainables.tune_trainable``)
and the rows after it are trained again, deterministically, so a gap left by rows that died in the
driver's buffer is filled and a row already written is not written twice. After each Tune run,
:func:`reconcile` compares every seed's MLflow history with the final checkpoint of its trial (the
durable record on the Tune storage) and writes what is missing.
"""

from __future__ import annotations

import collections
import pickle
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from records import names as N
from records.store import seed_run_filter
from trainables.ppo.metrics import ENV_STEPS
from trainables.trial_config import DIVERGENCE, HISTORY, HISTORY_FILE, p_key, split_params, trial_configs

MAX_BATCH = 1000  # MLflow's limit of metrics per log_batch call


EXPERIMENT_KIND = ("mlflow.experimentKind", "custom_model_development")
"""MLflow 3's experiment-type tag: a study is model development, so the UI opens its runs table rather
than the GenAI (traces) view."""


def get_or_create_experiment(client: MlflowClient, name: str) -> str:
    """The id of the experiment ``name``, created (or restored from deleted) if needed.

    The experiment carries MLflow 3's experiment-type tag and the saved UI views "threshold: compare p"
    and "threshold: control arms" (``study.ui.saved_view_tags``: the seed runs grouped by p and arm,
    every run shown, the judged values), which :func:`study.ui.saved_view_link` opens (the threshold
    stage rewrites them with its ``kl_estimate``, ``study.views``)."""
    from study.ui import saved_view_tags

    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        experiment_id = client.create_experiment(name, tags=dict([EXPERIMENT_KIND]))
        experiment = client.get_experiment(experiment_id)
    if experiment.lifecycle_stage == "deleted":
        client.restore_experiment(experiment.experiment_id)
    for key, value in (EXPERIMENT_KIND, *saved_view_tags(experiment.creation_time)):
        if experiment.tags.get(key) is None:
            client.set_experiment_tag(experiment.experiment_id, key, value)
    return experiment.experiment_id


def new_stage_run(client: MlflowClient, experiment_id: str, stage: str, params: Mapping[str, Any]) -> str:
    """A new parent run for a stage, with the stage's settings as params."""
    run = client.create_run(experiment_id, run_name=stage, tags={N.TAG_ROLE: N.ROLE_STAGE, N.TAG_STAGE: stage})
    client.log_batch(run.info.run_id, params=[Param(k, str(v)[:6000]) for k, v in params.items()])
    return run.info.run_id


def end_stage_run(client: MlflowClient, run_id: str, status: str, metrics: Mapping[str, float] | None = None,
                  error: str | None = None) -> None:
    """Mark a stage run ended: FINISHED with its summary metrics, or FAILED (KILLED) with the reason."""
    timestamp = int(time.time() * 1000)
    client.log_batch(run_id, metrics=[Metric(k, float(v), timestamp, 0) for k, v in (metrics or {}).items()],
                     tags=[RunTag(N.TAG_ERROR, error[:5000])] if error else [])
    client.set_terminated(run_id, status)


STATE_ARTIFACT = "study_state/{stage}.json"
"""A stage run's copy of its stage's part of the study state file (plan, fingerprint, waves, choices)."""


def mirror_stage_state(tracking_uri: str, stage: str, stage_state: Any, written: dict[str, str]) -> None:
    """Log the stage's state to its stage run when it changed since the last call (``written``: the text
    last logged per stage)."""
    import dataclasses
    import json

    text = json.dumps(dataclasses.asdict(stage_state), indent=1, sort_keys=True, default=str)
    if written.get(stage) == text or not stage_state.mlflow_run_id:
        return
    MlflowClient(tracking_uri).log_text(stage_state.mlflow_run_id, text, STATE_ARTIFACT.format(stage=stage))
    written[stage] = text


def read_stage_state(client: MlflowClient, run_id: str, stage: str) -> dict[str, Any] | None:
    """The stage state a stage run holds (``mirror_stage_state``), or None."""
    import json
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        try:
            path = client.download_artifacts(run_id, STATE_ARTIFACT.format(stage=stage), folder)
        except Exception:  # noqa: BLE001 - no such artifact (a run written before the mirror existed)
            return None
        return json.loads(Path(path).read_text())


def reopen_run(client: MlflowClient, run_id: str) -> None:
    """Mark a run RUNNING again (a resumed stage)."""
    client.update_run(run_id, status="RUNNING")


def _short(key: str) -> str:
    return {"subsample_fraction": "p", "update_epochs": "epochs"}.get(key, key)


def _text(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def run_name(stage: str, trial_id: str, config: Any, keys: Sequence[str], several_seeds: bool) -> str:
    """``threshold p=0.75 seed=3`` / ``tune p=0.75 epochs=8 d_model=96 #a1b2c seed=0``: the varied
    settings (``keys``), then for the tune stage the trial's short id, then the seed."""
    parts = [stage] + [f"{_short(k)}={_text(getattr(config, k))}" for k in keys if k != "method"]
    if "method" in keys and config.method in ("steps_matched", "resampled"):
        parts.append(config.method)  # the threshold stage's control arms
    if stage == N.STAGE_TUNE:
        parts.append(f"#{trial_id.split('_')[-1]}")
    if stage != N.STAGE_TUNE or several_seeds:
        parts.append(f"seed={config.seed}")
    return " ".join(parts)


def _params(config: Any, preset: str | None) -> list[Param]:
    values = {**config.to_dict(), "preset": preset}
    values["subsample_fraction"] = p_key(config.subsample_fraction)  # as the tag writes it
    return [Param(k, str(v)) for k, v in values.items()]


def rows_to_metrics(rows: Sequence[Mapping[str, float]], timestamp: int) -> list[list[Metric]]:
    """Rows -> metric batches of at most MAX_BATCH metrics, each holding whole rows (step = env_steps).

    Every value a row holds is logged, non-finite ones too: absent means "not measured", and a present
    NaN or inf is a divergence that must stay visible (docs/metrics.md).
    """
    batches: list[list[Metric]] = []
    batch: list[Metric] = []
    for row in rows:
        step = int(row[ENV_STEPS])
        metrics = [Metric(key, float(value), timestamp, step) for key, value in row.items()]
        if batch and len(batch) + len(metrics) > MAX_BATCH:
            batches.append(batch)
            batch = []
        batch.extend(metrics)
    if batch:
        batches.append(batch)
    return batches


class SeedRunLogger:
    """Creates one nested MLflow run per (trial, seed) and logs its params, tags and metric histories.

    Its ``on_trial_*`` methods take Tune's hook arguments (a trial with ``trial_id``, ``config`` and
    ``last_result``; a result dict); ``study.callbacks.MlflowTrialLogger`` makes it a Tune callback. A
    run is found again by its tags (stage run, trial id, seed) when a resumed study meets it, so a trial
    that resumes keeps its runs.
    """

    def __init__(self, tracking_uri: str, experiment_id: str, parent_run_id: str, stage: str,
                 name_keys: Sequence[str], record: Mapping[str, str] | None = None,
                 command: Callable[[Any, str | None], str] | None = None, flush_seconds: float = 5.0) -> None:
        """``name_keys``: the config names a run's name shows; ``record``: reproducibility tags shared by
        every run; ``command(config, preset)``: the standalone command of one seed."""
        self.tracking_uri = tracking_uri
        self.experiment_id = experiment_id
        self.parent_run_id = parent_run_id
        self.stage = stage
        self.name_keys = tuple(name_keys)
        self.record = dict(record or {})
        self.command = command
        self.flush_seconds = flush_seconds
        self._init_session()

    def _init_session(self) -> None:
        """State of this driver session only: rebuilt after a pickle (Tune saves callbacks with the
        experiment state) from MLflow, which is the truth about what is written."""
        self._client: MlflowClient | None = None
        self._runs: dict[tuple[str, int], str] = {}
        self._logged: dict[str, set[int]] = {}
        self._ended: set[str] = set()
        self._buffer: list[tuple[str, list[Mapping[str, float]]]] = []
        self._last_flush = time.monotonic()
        # Batches handed to the writer thread, oldest first.
        self._pending: collections.deque[tuple[str, list[Metric]]] = collections.deque()
        self._cond = threading.Condition()
        self._writer: threading.Thread | None = None
        self._write_error: BaseException | None = None

    def __getstate__(self) -> dict[str, Any]:
        keep = ("tracking_uri", "experiment_id", "parent_run_id", "stage", "name_keys", "record", "command",
                "flush_seconds")
        return {k: self.__dict__[k] for k in keep}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._init_session()

    @property
    def client(self) -> MlflowClient:
        if self._client is None:
            self._client = MlflowClient(self.tracking_uri)
        return self._client

    # -- runs ------------------------------------------------------------------------------------------
    def _run_for(self, trial: Any, seed: int) -> str:
        key = (trial.trial_id, seed)
        if key in self._runs:
            return self._runs[key]
        found = self.client.search_runs([self.experiment_id], filter_string=seed_run_filter(
            self.parent_run_id, trial.trial_id, seed), max_results=1)
        if found:
            run_id = found[0].info.run_id
            self._logged[run_id] = {int(m.step) for m in self.client.get_metric_history(run_id, ENV_STEPS)}
            if found[0].data.tags.get(N.TAG_TRIAL_STATUS) in (N.STATUS_DIVERGED, N.STATUS_COMPLETED):
                if found[0].info.status == "RUNNING":  # the driver died between the tag and the end
                    self.client.set_terminated(run_id, "FAILED" if found[0].data.tags[N.TAG_TRIAL_STATUS]
                                               == N.STATUS_DIVERGED else "FINISHED")
                self._ended.add(run_id)
            else:
                self.client.update_run(run_id, status="RUNNING")
        else:
            configs = {c.seed: c for c in trial_configs(trial.config)}
            config = configs[seed]
            preset = split_params(trial.config)[1].preset
            tags = {
                N.TAG_PARENT: self.parent_run_id, N.TAG_ROLE: N.ROLE_TRIAL, N.TAG_STAGE: self.stage,
                N.TAG_ENV: config.env_id, N.TAG_METHOD: config.method, N.TAG_P: p_key(config.subsample_fraction),
                N.TAG_GROUP: N.group_name(p_key(config.subsample_fraction), config.method),
                N.TAG_SEED: str(config.seed), N.TAG_TRIAL_ID: trial.trial_id, **self.record,
            }
            if self.command is not None:
                tags[N.TAG_REPRO_COMMAND] = self.command(config, preset)
            name = run_name(self.stage, trial.trial_id, config, self.name_keys, len(configs) > 1)
            run_id = self.client.create_run(self.experiment_id, run_name=name, tags=tags).info.run_id
            self.client.log_batch(run_id, params=_params(config, preset))
            self._logged[run_id] = set()
        self._runs[key] = run_id
        return run_id

    def _seeds(self, trial: Any) -> list[int]:
        return [c.seed for c in trial_configs(trial.config)]

    def on_trial_start(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        for seed in self._seeds(trial):
            self._run_for(trial, seed)

    def on_trial_result(self, iteration: int, trials: list, trial: Any, result: dict, **info: Any) -> None:
        for seed_text, rows in (result.get(HISTORY) or {}).items():
            run_id = self._run_for(trial, int(seed_text))
            logged = self._logged[run_id]
            new = [row for row in rows if int(row[ENV_STEPS]) not in logged]
            logged.update(int(row[ENV_STEPS]) for row in new)
            if new:
                self._buffer.append((run_id, new))
        diverged = result.get(DIVERGENCE) or {}
        for seed_text, where in diverged.items():
            run_id = self._run_for(trial, int(seed_text))
            if run_id not in self._ended:
                self._end_run(run_id, "FAILED", N.STATUS_DIVERGED, {
                    N.TAG_DIVERGED_METRIC: where["metric"], N.TAG_DIVERGED_UPDATE: str(where["update"]),
                    N.TAG_DIVERGED_VALUE: str(where["value"])})
        if time.monotonic() - self._last_flush > self.flush_seconds:
            self.flush()

    def _end_run(self, run_id: str, status: str, trial_status: str, tags: Mapping[str, str] | None = None) -> None:
        self.flush(wait=True)
        self.client.log_batch(run_id, tags=[RunTag(k, v) for k, v in {N.TAG_TRIAL_STATUS: trial_status,
                                                                         **(tags or {})}.items()])
        self.client.set_terminated(run_id, status)
        self._ended.add(run_id)

    def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        # Tune marks the last result of a trial its scheduler stopped with done=True as well, so
        # completion is read from the env steps reached, not from "done".
        last = trial.last_result or {}
        for config in trial_configs(trial.config):
            run_id = self._run_for(trial, config.seed)
            if run_id in self._ended:
                continue
            done = last.get(ENV_STEPS, 0) >= config.total_steps
            self._end_run(run_id, "FINISHED", N.STATUS_COMPLETED if done else N.STATUS_STOPPED)

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        """The trial failed for good (Tune calls ``on_trial_recover`` instead while retries are left)."""
        reason = trial_error(trial)
        for seed in self._seeds(trial):
            run_id = self._run_for(trial, seed)
            if run_id not in self._ended:
                self._end_run(run_id, "FAILED", N.STATUS_FAILED, {N.TAG_ERROR: reason[:5000]})

    def on_experiment_end(self, trials: list, **info: Any) -> None:
        self.flush(wait=True)

    # -- writing ---------------------------------------------------------------------------------------
    def flush(self, wait: bool = False) -> None:
        """Hand every buffered row to the writer thread, in whole-row batches of at most MAX_BATCH.

        With ``wait``, return once everything is written. Raises RuntimeError when a write failed.
        """
        self._raise_write_error()
        timestamp = int(time.time() * 1000)
        with self._cond:
            for run_id, rows in self._buffer:
                self._pending.extend((run_id, batch) for batch in rows_to_metrics(rows, timestamp))
            self._buffer = []
            self._last_flush = time.monotonic()
            if self._pending and (self._writer is None or not self._writer.is_alive()):
                self._writer = threading.Thread(target=self._write_pending, name="mlflow-writer", daemon=True)
                self._writer.start()
            self._cond.notify_all()
            if wait:
                self._cond.wait_for(lambda: not self._pending or self._write_error is not None)
        self._raise_write_error()

    def _write_pending(self) -> None:
        """The writer thread: writes batches oldest first until none is left, then ends."""
        while True:
            with self._cond:
                if not self._pending:
                    return
                run_id, metrics = self._pending[0]
            try:
                self.client.log_batch(run_id, metrics=metrics)
            except BaseException as exc:  # noqa: BLE001 - handed to the driver's thread, raised there
                with self._cond:
                    self._write_error = exc
                    self._cond.notify_all()
                return
            with self._cond:
                self._pending.popleft()
                self._cond.notify_all()

    def _raise_write_error(self) -> None:
        if self._write_error is not None:
            raise RuntimeError(f"writing metrics to MLflow at {self.tracking_uri} failed: "
                               f"{type(self._write_error).__name__}: {self._write_error}") from self._write_error


def trial_error(trial: Any) -> str:
    """The last line of a failed trial's error (its error file), or a generic reason."""
    path = getattr(trial, "error_file", None)
    if path:
        try:
            lines = [line for line in Path(path).read_text().splitlines() if line.strip()]
            if lines:
                return lines[-1]
        except OSError:
            pass
    return "the trial failed (no error file)"


def newest_checkpoint_rows(trial_dir: Path) -> list[list[Mapping[str, float]]] | None:
    """The rows of the newest checkpoint in a trial's folder that can be read (a checkpoint cut short
    by a kill is passed over), or None."""
    for folder in sorted(trial_dir.glob("checkpoint_*"), reverse=True):
        try:
            with open(folder / HISTORY_FILE, "rb") as handle:
                return pickle.load(handle)
        except (OSError, EOFError, pickle.UnpicklingError):
            continue
    return None


def reconcile(tracking_uri: str, experiment_id: str, parent_run_id: str, results: Any) -> list[str]:
    """Fill every seed run's MLflow history from its trial's newest checkpoint on the Tune storage, and
    end the seed runs of ended trials that a killed driver left RUNNING.

    The checkpoint holds every row the trial trained up to it; a row whose env_steps the run lacks is
    written, none twice. The newest checkpoint in the trial's folder is read, which can be newer than
    the one Tune's saved state names (a trial Optuna held as finished when the driver died,
    ``study.search.reconcile_with_tune``). Returns a line per run that was changed.
    """
    client = MlflowClient(tracking_uri)
    notes = []
    for result in results:
        if result.config is None:
            continue
        trial_id = result.metrics.get("trial_id") if result.metrics else None
        if trial_id is None:
            continue
        rows_per_seed = None
        if getattr(result, "path", None) and not _is_uri(result.path):
            rows_per_seed = newest_checkpoint_rows(Path(result.path))
        checkpoint = getattr(result, "checkpoint", None)
        if rows_per_seed is None and checkpoint is not None:
            with checkpoint.as_directory() as folder:
                path = Path(folder) / HISTORY_FILE
                if path.exists():
                    with open(path, "rb") as handle:
                        rows_per_seed = pickle.load(handle)
        ended = bool(result.metrics.get("done")) and result.error is None
        for index, config in enumerate(trial_configs(result.config)):
            found = client.search_runs([experiment_id], filter_string=seed_run_filter(
                parent_run_id, trial_id, config.seed), max_results=1)
            if not found:
                continue
            run_id = found[0].info.run_id
            rows = rows_per_seed[index] if rows_per_seed is not None and index < len(rows_per_seed) else []
            logged = {int(m.step) for m in client.get_metric_history(run_id, ENV_STEPS)}
            missing = [row for row in rows if int(row[ENV_STEPS]) not in logged]
            if missing:
                for batch in rows_to_metrics(missing, int(time.time() * 1000)):
                    client.log_batch(run_id, metrics=batch)
                notes.append(f"trial {trial_id} seed {config.seed}: {len(missing)} update(s) written from "
                             "its checkpoint")
            if ended and found[0].info.status == "RUNNING":
                status = found[0].data.tags.get(N.TAG_TRIAL_STATUS)  # set, when the driver died before the end
                if status is None:
                    reached = max([int(r[ENV_STEPS]) for r in rows] + list(logged) + [0])
                    status = N.STATUS_COMPLETED if reached >= config.total_steps else N.STATUS_STOPPED
                    client.set_tag(run_id, N.TAG_TRIAL_STATUS, status)
                client.set_terminated(run_id, "FAILED" if status in (N.STATUS_DIVERGED, N.STATUS_FAILED) else "FINISHED")
                notes.append(f"trial {trial_id} seed {config.seed}: its run ended ({status}); the driver "
                             "had died before it could say so")
    return notes


def _is_uri(path: str) -> bool:
    return "://" in str(path)
