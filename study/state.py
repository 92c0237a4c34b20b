"""The study's own state: one JSON file beside its Tune storage, so that resuming needs no MLflow tags.

``<storage>/<study name>/study_state.json`` records per stage what was planned (the resolved plan and its
fingerprint), where its Tune experiment folders are, its MLflow stage run, its status and what it chose
(the tune stage's best settings per p, the threshold stage's seed waves). Tune experiment folders of a
stage live beside it: ``<storage>/<study name>/<stage>-<timestamp>[-wave<k>]``.

The fingerprint is a hash of a stage's resolved plan (every trial's config, the grid, the seeds plan,
the budgets, scheduler and searcher): ``--resume`` of a stage whose plan changed stops before Ray starts
and says what changed (:func:`plan_diff`). Seeds added by the threshold stage's adaptive waves are part
of the plan's *seeds plan* (initial, step, max), not of the plan itself, so they are not a change.

Read and written through ``pyarrow.fs``, like Tune's own storage, so a cloud ``--storage-path`` works.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import pyarrow.fs

STATE_FILE = "study_state.json"

RUNNING, FINISHED, FAILED = "running", "finished", "failed"


def study_folder(storage: str, name: str) -> str:
    """The study's folder in the Tune storage: ``<storage>/<name>``."""
    return f"{storage.rstrip('/')}/{name}"


def fingerprint(plan: dict[str, Any]) -> str:
    """A short, stable hash of a resolved plan (canonical JSON: sorted keys, floats as Python writes them)."""
    text = json.dumps(plan, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _diff(old: Any, new: Any, key: str, out: list[str]) -> None:
    if isinstance(old, dict) and isinstance(new, dict):
        # Plain values first, then nested sections, so the headline changes (grid, budget) lead.
        for k in sorted(set(old) | set(new), key=lambda k: (isinstance(old.get(k, new.get(k)), dict), str(k))):
            where = f"{key}.{k}" if key else str(k)
            if k not in old:
                out.append(f"{where}: added")
            elif k not in new:
                out.append(f"{where}: removed")
            else:
                _diff(old[k], new[k], where, out)
    elif old != new:
        out.append(f"{key}: {old!r} -> {new!r}")


def plan_diff(old: dict[str, Any], new: dict[str, Any], limit: int = 12) -> list[str]:
    """Lines "key: old -> new" (or "key: added / removed") for what differs, at most ``limit``."""
    lines: list[str] = []
    _diff(old, new, "", lines)
    if len(lines) > limit:
        lines = lines[:limit] + [f"... and {len(lines) - limit} more"]
    return lines


@dataclass
class Wave:
    """One Tune run of a stage (the tune stage has one; the threshold stage one per seed wave)."""

    path: str
    """The Tune experiment folder."""
    trials: list[dict[str, Any]]
    """What the wave runs: for the threshold stage ``{"p": p, "seeds": [...]}`` per trial."""
    status: str = RUNNING
    """running; finished (every trial ended well); failed (a trial failed for good: --resume retries it)."""
    summary: dict[str, float] = field(default_factory=dict)
    """The wave's seed summary when it last ended (trials, seed_runs, env_steps, diverged_seeds,
    best_eval_return): a resumed stage sums its waves' summaries."""
    failed: list[str] = field(default_factory=list)
    """The wave's trials that failed for good when it last ended (as in ``StageState.failed_trials``)."""
    recovered: bool = False
    """Rebuilt from MLflow (``--resume`` without the Tune storage): the wave's seed runs that MLflow holds
    complete count, the others run again from the start (``study.stages.recovery.recover_state``)."""
    rerun: list[dict[str, Any]] = field(default_factory=list)
    """A recovered threshold wave's current Tune run: ``{"cells": [...], "seeds": [...]}`` per trial."""


@dataclass
class StageState:
    """What the state file knows of one stage."""

    status: str
    fingerprint: str
    plan: dict[str, Any]
    mlflow_run_id: str
    started: str = field(default_factory=lambda: time.strftime("%Y-%m-%d %H:%M:%S"))
    waves: list[Wave] = field(default_factory=list)
    result: dict[str, Any] = field(default_factory=dict)
    """What the stage chose: the tune stage's ``best_per_p``, ``search`` (the search it really ran: a grid,
    Optuna's TPE or random) and, when Optuna searched, ``optuna_study`` (the threshold stage's p* is on
    its analysis run in MLflow, not here)."""
    failed_trials: list[str] = field(default_factory=list)
    """Trials that failed for good (after their retries), as "<trial id> (p=<p>, seeds [...]): <reason>"."""


@dataclass
class StudyState:
    """The whole state file."""

    name: str
    stages: dict[str, StageState] = field(default_factory=dict)

    @staticmethod
    def _fs(storage: str) -> tuple[pyarrow.fs.FileSystem, str]:
        return pyarrow.fs.FileSystem.from_uri(storage)

    @classmethod
    def load(cls, storage: str, name: str) -> StudyState:
        """The study's state, or an empty one when the study has none yet."""
        fs, root = cls._fs(storage)
        path = f"{study_folder(root, name)}/{STATE_FILE}"
        if fs.get_file_info(path).type != pyarrow.fs.FileType.File:
            return cls(name)
        with fs.open_input_stream(path) as handle:
            data = json.loads(handle.read().decode())
        stages = {}
        for stage, raw in data.get("stages", {}).items():
            waves = [Wave(**w) for w in raw.pop("waves", [])]
            stages[stage] = StageState(**raw, waves=waves)
        return cls(data.get("name", name), stages)

    def save(self, storage: str) -> None:
        """Write the file (a temporary file, then a rename, where the filesystem can)."""
        fs, root = self._fs(storage)
        folder = study_folder(root, self.name)
        fs.create_dir(folder, recursive=True)
        text = json.dumps({"name": self.name, "stages": {k: asdict(v) for k, v in self.stages.items()}},
                          indent=1, default=str)
        tmp = f"{folder}/{STATE_FILE}.tmp"
        with fs.open_output_stream(tmp) as handle:
            handle.write(text.encode())
        fs.move(tmp, f"{folder}/{STATE_FILE}")
