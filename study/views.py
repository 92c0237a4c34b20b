"""What a study's MLflow store needs so that the UI compares what the threshold report judges.

    python -m study.views [--experiment NAME] [--tracking-uri URI]

For one experiment (default: the only one with threshold seed runs) it

- tags every seed run lacking it with its compared group (``records.names.TAG_GROUP``: ``1 vanilla``,
  ``0.75 subsample``, ``0.75 steps_matched``; a study writes it itself, an import of an archive from
  before the tag adds it, ``records.store.tag_groups``);
- logs on each threshold seed run the per-seed values the report compares (:func:`judged_values`:
  ``judged/final return``, ``judged/<metric> tail``, ``judged/<metric> learning noise``, ...), computed
  by the analysis itself (``analysis.analyse``, the settings the threshold stage run recorded), so the
  UI's table and charts show exactly the numbers the verdicts rest on;
- writes the two saved views (``study.ui.saved_view_tags``) to the experiment, replacing older ones.

The threshold stage does the last two after each seed wave (:func:`log_judged`), so a study's store
has them; for a store imported from a committed archive, run this command once after the import
(seconds: the analysis reads every history once). Running it again logs the values again at the next
step (the UI shows the latest); nothing else changes. Exit code 0, 2 with one ``error:`` line for a
bad store or experiment.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

from records import names as N

LOG_SCALE_CRITERIA = "variability"
"""Every variability is judged as the log of the floored noise SD; it is logged as the SD itself."""


def readable(metric: str, criterion: str, value: float) -> float:
    """A per-seed value as judged -> as logged: a variability and a critic_loss level are judged as logs
    (ratios) and logged in the metric's own units (``exp``); everything else as judged."""
    from analysis.margins import LOG_LEVEL_METRICS

    if criterion.startswith(LOG_SCALE_CRITERIA) or (criterion.startswith("level") and metric in LOG_LEVEL_METRICS):
        return math.exp(value)
    return value


def _logged_metric(metric: str, kl_estimate: str) -> str:
    from trainables.ppo.metrics import KL

    return kl_estimate if metric == KL else metric


def _env_values(env: Any, p_runs: Mapping[tuple[float, int], str], only_p: set[float] | None) -> dict[str, dict[str, float]]:
    """run id -> {judged key: value} from one EnvResult's seed values (``p_runs``: (p, seed) -> run id)."""
    out: dict[str, dict[str, float]] = {}
    for (metric, criterion), by_p in env.seed_values.items():
        key = N.judged_key(_logged_metric(metric, env.kl_estimate), criterion)
        for p, by_seed in by_p.items():
            if only_p is not None and p not in only_p:
                continue
            for seed, value in by_seed.items():
                run_id = p_runs.get((p, seed))
                if run_id is not None and math.isfinite(value):
                    out.setdefault(run_id, {})[key] = readable(metric, criterion, value)
    return out


def judged_values(source: Any, settings: Any = None, facts: Mapping[str, Any] | None = None) -> dict[str, dict[str, float]]:
    """run id -> {``judged/...`` key: value} for every threshold seed run the report uses.

    ``source``: a ``records.source.RunSource``; ``settings``: ``analysis.loader.AnalysisSettings``
    (default: those the analysed threshold stage run recorded); ``facts``: EnvFacts per env (default
    ``analysis.margins.env_facts``). The compared arm's values are those of ``analysis.analyse`` on its
    runs, as the report calls it; a control arm's are those the same analysis gives its runs put in
    place of a p beside the baseline (the same windows, floors and reductions). A value the analysis
    has no number for (too few points in a window, no learning window) is not logged.
    """
    from analysis import analyse
    from analysis.loader import USED_STATUSES, analysed_stage, load_runs, source_settings
    from analysis.margins import env_facts
    from analysis.model import BASELINE_P, RunKey
    from analysis.report import SPENDING

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the report lists what the analysis warns about
        settings = settings or source_settings(source)
        stage = analysed_stage(source)
        loaded = load_runs(source, stage.run_id if stage is not None else None)
        # The run each (arm, key) of the loader stands for: the latest usable one, as the loader chooses.
        run_of: dict[tuple[str, RunKey], str] = {}
        for run in sorted(source.trial_runs(stage.run_id if stage is not None else None), key=lambda r: r.start_time):
            tags = run.tags
            if tags.get(N.TAG_TRIAL_STATUS, N.STATUS_COMPLETED) not in USED_STATUSES:
                continue
            try:
                key = RunKey(tags[N.TAG_ENV], float(tags[N.TAG_P]), int(float(tags[N.TAG_SEED])))
            except (KeyError, ValueError):
                continue
            method = tags.get(N.TAG_METHOD, "subsample")
            run_of[("subsample" if method in N.COMPARED_METHODS else method, key)] = run.run_id
        envs = sorted({k.env_id for k in loaded.runs})
        facts = {e: (facts or {}).get(e) or env_facts(e) for e in envs}

        def analysed(runs: Mapping[RunKey, Any]) -> Any:
            return analyse(runs, {e: facts[e] for e in {k.env_id for k in runs}}, settings.margins, settings.alpha,
                           settings.looks, kl_estimate=settings.kl_estimate, max_seeds=settings.max_seeds,
                           spending=SPENDING)

        out: dict[str, dict[str, float]] = {}
        for env_id, env in analysed(loaded.runs).envs.items():
            p_runs = {(k.p, k.seed): run_of[("subsample", k)] for k in loaded.runs
                      if k.env_id == env_id and ("subsample", k) in run_of}
            out.update(_env_values(env, p_runs, None))
        for arm, arm_runs in sorted(loaded.arms.items()):
            for env_id in envs:
                mine = {k: v for k, v in arm_runs.items() if k.env_id == env_id and k.p != BASELINE_P}
                if not mine:
                    continue
                base = {k: v for k, v in loaded.runs.items() if k.env_id == env_id and k.p == BASELINE_P}
                env = analysed({**base, **mine}).envs[env_id]
                p_runs = {(k.p, k.seed): run_of[(arm, k)] for k in mine if (arm, k) in run_of}
                out.update(_env_values(env, p_runs, {k.p for k in mine}))
    return out


def log_judged(client: Any, values: Mapping[str, Mapping[str, float]], step: int) -> int:
    """Log each run's judged values at ``step`` (the UI shows a run's latest step); returns the runs written."""
    from mlflow.entities import Metric

    timestamp = int(time.time() * 1000)
    for run_id, metrics in values.items():
        batch = [Metric(k, float(v), timestamp, step) for k, v in sorted(metrics.items())]
        for i in range(0, len(batch), 1000):
            client.log_batch(run_id, metrics=batch[i:i + 1000])
    return len(values)


def next_step(client: Any, run_ids: Sequence[str]) -> int:
    """One more than the largest step any of the runs logged ``judged/final return`` at (0: none yet)."""
    steps = [m.step for run_id in run_ids for m in client.get_metric_history(run_id, N.JUDGED_FINAL_RETURN)]
    return max(steps) + 1 if steps else 0


def write_saved_views(client: Any, experiment_id: str, kl_estimate: str | None = None) -> None:
    """Both saved views on the experiment, replacing a view of the same key whose state differs."""
    import json

    from study.ui import saved_view_tags

    experiment = client.get_experiment(experiment_id)
    for key, value in saved_view_tags(experiment.creation_time, kl_estimate):
        old = experiment.tags.get(key)
        try:
            same = old is not None and json.loads(old).get("state") == json.loads(value)["state"]
        except ValueError:
            same = False
        if not same:
            client.set_experiment_tag(experiment_id, key, value)


def prepare(client: Any, experiment: Any) -> dict[str, int]:
    """Group tags, judged values and saved views for one experiment (see the module's doc): counts."""
    from analysis.loader import source_settings
    from records.source import MlflowRunSource
    from records.store import tag_groups

    tagged = tag_groups(client, experiment.experiment_id)
    source = MlflowRunSource(client, experiment)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        settings = source_settings(source)
    values = judged_values(source, settings)
    written = log_judged(client, values, next_step(client, sorted(values)))
    write_saved_views(client, experiment.experiment_id, settings.kl_estimate)
    return {"tagged": tagged, "judged_runs": written}


def after_wave(tracking_uri: str, experiment_id: str, settings: Any, step: int) -> None:
    """The threshold stage's call after each seed wave: the group tags, the judged values of its runs so
    far at ``step`` (the wave, 0-based) and the saved views with its ``kl_estimate``. An analysis that is
    not possible yet (e.g. no p = 1 seed completed) logs nothing (the stage's own analysis says why); a
    store error or any other error is a warning line, not a failure of the study."""
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    from records.source import MlflowRunSource
    from records.store import tag_groups

    client = MlflowClient(tracking_uri)
    try:
        experiment = client.get_experiment(experiment_id)
        tag_groups(client, experiment_id)
        log_judged(client, judged_values(MlflowRunSource(client, experiment), settings), step)
        write_saved_views(client, experiment_id, settings.kl_estimate)
    except ValueError:  # ReportError, ThresholdError: nothing to judge yet. The stage's analysis before the
        pass            # next wave and the final report say why in one line each; a third would repeat it.
    except MlflowException as exc:
        print(f"[threshold] warning: no judged values logged after wave {step + 1} ({exc}); python -m "
              "study.views writes them later")
    except Exception as exc:  # noqa: BLE001 - a view step must never end a study; say what went wrong
        print(f"[threshold] warning: no judged values logged after wave {step + 1} "
              f"({type(exc).__name__}: {exc}); python -m study.views writes them later")


def main(argv: Sequence[str] | None = None) -> int:
    from mlflow.exceptions import MlflowException
    from mlflow.tracking import MlflowClient

    from analysis.loader import ReportError, find_experiment
    from analysis.model import ThresholdError
    from records.store import quiet_store_logs, resolve_tracking_uri

    parser = argparse.ArgumentParser(prog="python -m study.views", description=__doc__.split("\n\n")[0])
    parser.add_argument("--experiment", help="MLflow experiment (default: the only one with threshold runs)")
    parser.add_argument("--tracking-uri", default=None,
                        help=f"MLflow tracking URI (default: $MLFLOW_TRACKING_URI, else {N.DEFAULT_TRACKING_URI})")
    args = parser.parse_args(argv)
    uri = resolve_tracking_uri(args.tracking_uri)
    quiet_store_logs()
    started = time.monotonic()
    try:
        client = MlflowClient(uri)
        experiment = find_experiment(client, args.experiment)
        counts = prepare(client, experiment)
    except (ReportError, ThresholdError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except MlflowException as err:
        print(f"error: MLflow at {uri}: {err.message}", file=sys.stderr)
        return 2
    print(f"experiment '{experiment.name}' in {uri}: {counts['tagged']} seed run(s) given the group tag, judged "
          f"values logged on {counts['judged_runs']} threshold seed run(s), saved views written, in "
          f"{time.monotonic() - started:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
