"""Where a study's threshold runs are read from: :class:`RunSource`, the interface the analysis reads
(the threshold stage runs, their trial runs, metric histories), and its MLflow implementation. An
archive's tables are another (``records.archive.ArchiveRunSource``), so a report needs no store."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from mlflow.entities import Experiment, Run
from mlflow.tracking import MlflowClient

from records import names, store


@dataclass(frozen=True)
class RunRecord:
    """One run as the loader needs it, whatever holds it."""

    run_id: str
    start_time: int
    """Milliseconds since the epoch (0: unknown)."""
    tags: Mapping[str, str]
    params: Mapping[str, str]
    metrics: frozenset[str]
    """The metric keys the run logged."""
    status: str = "FINISHED"
    """The run's MLflow status (RUNNING while its trial trains)."""


class RunSource:
    """A study's runs: its threshold stage runs, their trial runs and metric histories."""

    name: str
    """The experiment's name."""

    def stage_runs(self) -> list[RunRecord]:
        """The threshold stage runs (tags role=stage, stage=threshold)."""
        raise NotImplementedError

    def trial_runs(self, stage_run_id: str | None, limit: int | None = None) -> list[RunRecord]:
        """The threshold trial runs (role=trial, stage=threshold) nested under that stage run (None: all)."""
        raise NotImplementedError

    def history(self, run_id: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
        """(steps, values) of one metric of a run, as logged (float arrays)."""
        raise NotImplementedError


def _record(run: Run) -> RunRecord:
    return RunRecord(run.info.run_id, run.info.start_time or 0, run.data.tags, run.data.params,
                     frozenset(run.data.metrics), run.info.status)


class MlflowRunSource(RunSource):
    """The runs of one experiment of an MLflow store."""

    def __init__(self, client: MlflowClient, experiment: Experiment) -> None:
        self.client, self.experiment, self.name = client, experiment, experiment.name

    def stage_runs(self) -> list[RunRecord]:
        return [_record(r) for r in store.search_all(
            self.client, self.experiment.experiment_id,
            f"tags.{names.TAG_ROLE} = '{names.ROLE_STAGE}' and tags.{names.TAG_STAGE} = '{names.STAGE_THRESHOLD}'")]

    def trial_runs(self, stage_run_id: str | None, limit: int | None = None) -> list[RunRecord]:
        found = store.search_all(self.client, self.experiment.experiment_id,
                                    store.trial_filter(names.STAGE_THRESHOLD, stage_run_id),
                                    **({"max_results": limit} if limit else {}))
        return [_record(r) for r in found]

    def history(self, run_id: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
        return store.metric_history(self.client, run_id, metric)
