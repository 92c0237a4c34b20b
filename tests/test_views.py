"""study.views on a real sqlite MLflow store: the group tag keeps arms apart, the judged values logged on
each seed run are the analysis's own per-seed values, the saved views, and the command's bad input."""

from __future__ import annotations

import json
import math
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from analysis import analyse
from analysis.criteria import final_return, variability, window_values
from analysis.loader import load_runs
from analysis.margins import ENV_FACTS, Margins
from analysis.model import History, SeedRun
from records import names
from records.source import MlflowRunSource
from records.store import search_all, tag_groups
from study import views
from study.ui import (COMPARED_FILTER, CONTROLS_FILTER, CONTROLS_VIEW_KEY, SAVED_VIEW_KEY, SAVED_VIEW_TAG_PREFIX,
                      judged_columns)
from test_report import ENV, log_threshold_study, log_trial, _histories
from trainables.ppo.metrics import CRITIC_LOSS, ENTROPY, EVAL_RETURN, KL, KL_AFTER

ARM_P = 0.8


@pytest.fixture(scope="module")
def study_store(tmp_path_factory: pytest.TempPathFactory) -> tuple[MlflowClient, str]:
    """'study': p in (1, 0.9, 0.8) x 5 seeds of the compared arm and the steps_matched control at 0.8
    (5 seeds whose entropy is 0.3 higher), as the runner tags them but without the group tag (an archive
    from before it); then ``study.views.prepare``."""
    root = tmp_path_factory.mktemp("views")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    client = MlflowClient(uri)
    exp_id, stage_id = log_threshold_study(client, root, "study", (1.0, 0.9, ARM_P), n_seeds=5, mechanism=True)
    rng = np.random.default_rng(7)
    for seed in range(5):
        histories = _histories(rng, ARM_P, mechanism=True)
        steps, values = histories[ENTROPY]
        histories[ENTROPY] = (steps, values + 0.3)
        log_trial(client, exp_id, stage_id, ARM_P, seed, histories, method="steps_matched", trial_id=f"c{seed}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        counts = views.prepare(client, client.get_experiment(exp_id))
    assert counts == {"tagged": 20, "judged_runs": 20}
    return client, exp_id


def _trials(client: MlflowClient, exp_id: str, filter_string: str = "") -> list:
    base = f"tags.{names.TAG_ROLE} = '{names.ROLE_TRIAL}'"
    return search_all(client, exp_id, base + (f" and {filter_string}" if filter_string else ""))


def _arm(run) -> str:  # noqa: ANN001
    method = run.data.tags[names.TAG_METHOD]
    return "compared" if method in names.COMPARED_METHODS else method


def _mixed(runs: list, tag: str) -> dict[str, set[str]]:
    """Groups (by ``tag``) whose runs come from more than one arm."""
    arms: dict[str, set[str]] = defaultdict(set)
    for run in runs:
        arms[run.data.tags[tag]].add(_arm(run))
    return {group: a for group, a in arms.items() if len(a) > 1}


def test_no_group_mixes_arms(study_store) -> None:
    client, exp_id = study_store
    runs = _trials(client, exp_id)
    assert len(runs) == 20 and all(names.TAG_GROUP in r.data.tags for r in runs)
    assert _mixed(runs, names.TAG_GROUP) == {}
    # The positive control: grouping by p alone (the view before) mixes the control arm into p = 0.8's line.
    assert _mixed(runs, names.TAG_P) == {"0.8": {"compared", "steps_matched"}}
    assert sorted({r.data.tags[names.TAG_GROUP] for r in runs}, reverse=True) == [
        "1.0 vanilla", "0.9 subsample", "0.8 subsample", "0.8 steps_matched"]
    # The views' filters: the compared arm alone, and the control arm with the baseline beside it.
    compared = _trials(client, exp_id, COMPARED_FILTER.split(" and ", 1)[1])
    controls = _trials(client, exp_id, CONTROLS_FILTER.split(" and ", 1)[1])
    assert {_arm(r) for r in compared} == {"compared"} and len(compared) == 15
    assert sorted({r.data.tags[names.TAG_GROUP] for r in controls}) == ["0.8 steps_matched", "1.0 vanilla"]
    assert tag_groups(client, exp_id) == 0  # tagged once


def _analysis_runs(client: MlflowClient, exp_id: str):  # noqa: ANN202
    source = MlflowRunSource(client, client.get_experiment(exp_id))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded = load_runs(source)
        analysis = analyse(loaded.runs, {ENV: ENV_FACTS[ENV]}, Margins())
    return loaded, analysis.envs[ENV]


def test_logged_values_are_the_analysis_values(study_store) -> None:
    client, exp_id = study_store
    loaded, env = _analysis_runs(client, exp_id)
    assert env.kl_estimate == KL_AFTER
    runs = {(float(r.data.tags[names.TAG_P]), int(r.data.tags[names.TAG_SEED]), _arm(r)): r
            for r in _trials(client, exp_id)}
    checked = 0
    for (metric, criterion), by_p in env.seed_values.items():
        key = names.judged_key(KL_AFTER if metric == KL else metric, criterion)
        for p, by_seed in by_p.items():
            for seed, value in by_seed.items():
                logged = runs[(p, seed, "compared")].data.metrics[key]
                judged = math.log(logged) if (criterion.startswith("variability")
                                              or (metric == CRITIC_LOSS and criterion.startswith("level"))) else logged
                assert judged == pytest.approx(value, rel=1e-12, abs=1e-12), (key, p, seed)
                checked += 1
    assert checked == 15 * 21  # every seed of the compared arm, every criterion (this store has them all)
    assert set(judged_columns()) == {k for r in runs.values() for k in r.data.metrics if k.startswith("judged/")}
    # The control arm: the analysis's own reductions on the same windows, worked out here from its histories.
    final, tail = env.windows["final"], env.windows["tail"]
    for seed in range(5):
        run = runs[(ARM_P, seed, "steps_matched")]
        histories = {m: History(*map(np.asarray, zip(*[(h.step, h.value) for h in
                                                      client.get_metric_history(run.info.run_id, m)])))
                     for m in (EVAL_RETURN, ENTROPY)}
        expected_final = final_return(SeedRun(histories, names.STATUS_COMPLETED), final,
                                      ENV_FACTS[ENV].random_return)[0]
        assert run.data.metrics[names.JUDGED_FINAL_RETURN] == pytest.approx(expected_final, rel=1e-12)
        entropy = window_values(histories[ENTROPY], tail)
        assert run.data.metrics[names.judged_key(ENTROPY, "level_tail")] == pytest.approx(np.mean(entropy), rel=1e-12)
        # The control arm's entropy sits 0.3 above the compared arm's at the same p: the columns show it.
        compared = runs[(ARM_P, seed, "compared")].data.metrics[names.judged_key(ENTROPY, "level_tail")]
        assert run.data.metrics[names.judged_key(ENTROPY, "level_tail")] - compared == pytest.approx(0.3, abs=0.05)
        noise = max(variability(entropy), 1e-300)
        assert run.data.metrics[names.judged_key(ENTROPY, "variability_tail")] >= noise * (1 - 1e-12)


def test_saved_views_written_and_rewritten(study_store) -> None:
    client, exp_id = study_store
    tags = client.get_experiment(exp_id).tags
    for key, filter_string in ((SAVED_VIEW_KEY, COMPARED_FILTER), (CONTROLS_VIEW_KEY, CONTROLS_FILTER)):
        state = json.loads(json.loads(tags[SAVED_VIEW_TAG_PREFIX + key])["state"])
        assert state["searchFilter"] == filter_string
        assert state["groupBy"]["groupByKeys"] == [{"mode": "tag", "groupByData": names.TAG_GROUP}]
        assert state["selectedColumns"] == [f"metrics.`{m}`" for m in judged_columns()]
    # An old view of the same key (grouped by subsample_fraction) is replaced; an up-to-date one is kept.
    old = json.dumps({"name": "x", "createdAt": 1, "state": json.dumps({"groupBy": names.TAG_P})})
    client.set_experiment_tag(exp_id, SAVED_VIEW_TAG_PREFIX + SAVED_VIEW_KEY, old)
    views.write_saved_views(client, exp_id, "kl")
    state = json.loads(json.loads(client.get_experiment(exp_id).tags[SAVED_VIEW_TAG_PREFIX + SAVED_VIEW_KEY])["state"])
    assert state["selectedColumns"] == [f"metrics.`{m}`" for m in judged_columns("kl")]
    assert "metrics.`judged/kl tail`" in state["selectedColumns"]
    views.write_saved_views(client, exp_id)


def test_a_second_run_logs_at_the_next_step(study_store, tmp_path: Path) -> None:
    client, exp_id = study_store
    run = _trials(client, exp_id)[0]
    before = client.get_metric_history(run.info.run_id, names.JUDGED_FINAL_RETURN)
    assert views.main(["--tracking-uri", client.tracking_uri, "--experiment", "study"]) == 0
    after = client.get_metric_history(run.info.run_id, names.JUDGED_FINAL_RETURN)
    assert [m.step for m in before] == [0] and [m.step for m in after] == [0, 1]
    assert after[0].value == after[1].value


def test_command_bad_input(study_store, capsys: pytest.CaptureFixture[str]) -> None:
    client, _ = study_store
    assert views.main(["--tracking-uri", client.tracking_uri, "--experiment", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "'nope'" in err[0], err
