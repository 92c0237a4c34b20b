"""MLflow wiring: experiment and stage runs, and a Tune callback that logs every trial from the driver.

Logging happens only in the driver (one writer for sqlite) and is batched: metrics are buffered and sent
with ``MlflowClient.log_batch`` (at most 1000 metrics a call), not one call per metric. The layout is
described in ``study/names.py``.

Metric batches are written by a background thread of the driver. Tune hands a trial its next iteration
only after the driver has run every callback on its last result, so a synchronous write (about 50 ms for
a 1000-metric batch on sqlite here) would stall a running trial; the thread lets trials go on while
MLflow writes. A trial's metrics are all written before its run is marked finished.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient
from ray import tune

from study import names as N
from trainables.ppo.metrics import ENV_STEPS, METRIC_NAMES
from trainables.tune_trainable import HISTORY, resolve_config

MAX_BATCH = 1000  # MLflow's limit of metrics per log_batch call


def get_or_create_experiment(client: MlflowClient, name: str) -> str:
    """The id of the experiment ``name``, created (or restored from deleted) if needed."""
    experiment = client.get_experiment_by_name(name)
    if experiment is None:
        return client.create_experiment(name)
    if experiment.lifecycle_stage == "deleted":
        client.restore_experiment(experiment.experiment_id)
    return experiment.experiment_id


def latest_stage_run(client: MlflowClient, experiment_id: str, stage: str) -> Any | None:
    """The most recently started parent run of ``stage`` in the experiment, or None."""
    runs = client.search_runs([experiment_id], filter_string=(
        f"tags.{N.TAG_ROLE} = '{N.ROLE_STAGE}' and tags.{N.TAG_STAGE} = '{stage}'"),
        order_by=["attributes.start_time DESC"], max_results=1)
    return runs[0] if runs else None


def new_stage_run(client: MlflowClient, experiment_id: str, stage: str, tune_path: str,
                  params: dict[str, Any]) -> str:
    """A new parent run for a stage whose Tune experiment lives at ``tune_path``."""
    run = client.create_run(experiment_id, run_name=stage, tags={
        N.TAG_ROLE: N.ROLE_STAGE, N.TAG_STAGE: stage, N.TAG_TUNE_PATH: tune_path})
    client.log_batch(run.info.run_id, params=[Param(k, str(v)[:6000]) for k, v in params.items()])
    return run.info.run_id


def _row_metrics(row: dict[str, Any], step: int, timestamp: int) -> list[Metric]:
    # A row holds exactly what its update measured; a non-finite value is a divergence and is logged
    # as it is (MLflow stores NaN; docs/metrics.md).
    return [Metric(key, float(row[key]), timestamp, step) for key in METRIC_NAMES if key in row]


class MlflowTrialLogger(tune.Callback):
    """Creates one nested MLflow run per trial and logs its params, tags and metric histories.

    On resume, a trial that already has a run keeps it, and results at env steps already logged (reported
    again after restoring an older checkpoint) are skipped, so no history is duplicated.
    """

    def __init__(self, tracking_uri: str, experiment_id: str, parent_run_id: str, stage: str,
                 flush_seconds: float = 5.0, progress: Any = None) -> None:
        self.tracking_uri = tracking_uri
        self.experiment_id = experiment_id
        self.parent_run_id = parent_run_id
        self.stage = stage
        self.flush_seconds = flush_seconds
        self.progress = progress
        self._client: MlflowClient | None = None
        self._runs: dict[str, str] = {}
        self._last_step: dict[str, int] = {}
        self._buffer: dict[str, list[Metric]] = {}
        self._last_flush = time.monotonic()
        self._start_writer_state()

    def _start_writer_state(self) -> None:
        # Batches handed to the writer thread, oldest first; a batch leaves the deque once written, so
        # a pickled logger still holds every batch not yet written (see __getstate__).
        self._pending: collections.deque[tuple[str, list[Metric]]] = collections.deque()
        self._cond = threading.Condition()
        self._writer: threading.Thread | None = None
        self._write_error: BaseException | None = None

    @property
    def client(self) -> MlflowClient:
        if self._client is None:
            self._client = MlflowClient(self.tracking_uri)
        return self._client

    # Tune pickles callbacks with the experiment state; the client and the writer are rebuilt on demand.
    # Batches not yet written go back into the buffer, to be written after a restore. A batch written
    # twice (in flight while pickled) is harmless: MLflow skips a metric row identical to a logged one.
    def __getstate__(self) -> dict[str, Any]:
        with self._cond:
            pending = list(self._pending)
        state = {k: v for k, v in self.__dict__.items()
                 if k not in ("_pending", "_cond", "_writer", "_write_error")}
        buffer: dict[str, list[Metric]] = {}
        for run_id, metrics in pending:
            buffer.setdefault(run_id, []).extend(metrics)
        for run_id, metrics in self._buffer.items():
            buffer.setdefault(run_id, []).extend(metrics)
        state.update(_client=None, progress=None, _buffer=buffer)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._start_writer_state()

    def _existing_run(self, trial_id: str) -> str | None:
        runs = self.client.search_runs([self.experiment_id], filter_string=(
            f"tags.{N.TAG_PARENT} = '{self.parent_run_id}' and tags.{N.TAG_TRIAL_ID} = '{trial_id}'"),
            max_results=1)
        return runs[0].info.run_id if runs else None

    def _run_for(self, trial: Any) -> str:
        trial_id = trial.trial_id
        if trial_id in self._runs:
            return self._runs[trial_id]
        run_id = self._existing_run(trial_id)
        if run_id is not None:
            history = self.client.get_metric_history(run_id, ENV_STEPS)
            self._last_step[trial_id] = max((int(m.step) for m in history), default=-1)
            self.client.update_run(run_id, status="RUNNING")
        else:
            config = resolve_config(trial.config)
            tags = {
                N.TAG_PARENT: self.parent_run_id, N.TAG_ROLE: N.ROLE_TRIAL, N.TAG_STAGE: self.stage,
                N.TAG_ENV: config.env_id, N.TAG_METHOD: config.method,
                N.TAG_P: f"{config.subsample_fraction:g}", N.TAG_SEED: str(config.seed),
                N.TAG_TRIAL_ID: trial_id,
            }
            run = self.client.create_run(self.experiment_id, run_name=f"{self.stage}-{trial_id}", tags=tags)
            run_id = run.info.run_id
            params = {**config.to_dict(), "preset": trial.config.get("preset", "paper")}
            self.client.log_batch(run_id, params=[Param(k, str(v)) for k, v in params.items()])
            self._last_step[trial_id] = -1
        self._runs[trial_id] = run_id
        return run_id

    def on_trial_start(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        self._run_for(trial)

    def on_trial_result(self, iteration: int, trials: list, trial: Any, result: dict, **info: Any) -> None:
        run_id = self._run_for(trial)
        timestamp = int(time.time() * 1000)
        rows = result.get(HISTORY) or [result]
        buffer = self._buffer.setdefault(run_id, [])
        for row in rows:
            step = int(row[ENV_STEPS])
            if step <= self._last_step.get(trial.trial_id, -1):
                continue  # already logged before an interruption
            self._last_step[trial.trial_id] = step
            buffer.extend(_row_metrics(row, step, timestamp))
        if time.monotonic() - self._last_flush > self.flush_seconds:
            self.flush()

    def flush(self, wait: bool = False) -> None:
        """Hand every buffered metric to the writer thread, in batches of at most MAX_BATCH.

        With ``wait``, return once everything is written. Raises RuntimeError when a write failed.
        """
        self._raise_write_error()
        with self._cond:
            for run_id, metrics in self._buffer.items():
                for start in range(0, len(metrics), MAX_BATCH):
                    self._pending.append((run_id, metrics[start:start + MAX_BATCH]))
            self._buffer = {}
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

    def _finish(self, trial: Any, status: str, trial_status: str, error: str | None = None) -> None:
        run_id = self._run_for(trial)
        self.flush(wait=True)
        tags = [RunTag(N.TAG_TRIAL_STATUS, trial_status)]
        if error:
            tags.append(RunTag("error", error[:5000]))
        self.client.log_batch(run_id, tags=tags)
        self.client.set_terminated(run_id, status)
        if self.progress is not None:
            self.progress.trial_finished(trial, trial_status)

    def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        # Tune marks the last result of a trial its scheduler stopped with done=True as well, so
        # completion is read from the env steps reached, not from "done".
        last = trial.last_result or {}
        done = last.get(ENV_STEPS, 0) >= resolve_config(trial.config).total_steps
        self._finish(trial, "FINISHED", N.STATUS_COMPLETED if done else N.STATUS_STOPPED)

    def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
        error = None
        if getattr(trial, "error_file", None):
            try:
                with open(trial.error_file) as handle:
                    error = handle.read()
            except OSError:
                error = None
        self._finish(trial, "FAILED", "failed", error)

    def on_experiment_end(self, trials: list, **info: Any) -> None:
        self.flush(wait=True)
