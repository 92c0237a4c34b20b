"""analysis_summary: the summary.json shape the runner and the closing notes read."""

from __future__ import annotations

import json
import warnings

import pytest

from analysis.summary import analysis_summary
from analysis import ThresholdWarning, analyse
from threshold_helpers import ENV, FACTS, synthetic_runs
from trainables.ppo.metrics import STABILITY_METRICS

VERDICTS = {"equivalent", "different", "inconclusive", "insufficient"}


def entry_keys_ok(entry: dict[str, object]) -> None:
    assert entry["verdict"] in VERDICTS
    assert isinstance(entry["ci"], list) and len(entry["ci"]) == 2
    assert isinstance(entry["seeds"], list) and len(entry["seeds"]) == 2
    assert entry["seeds_needed"] is None or isinstance(entry["seeds_needed"], int)
    for key in ("estimate", "margin"):
        assert entry[key] is None or isinstance(entry[key], float)


def test_summary_has_the_agreed_shape_and_is_strict_json() -> None:
    runs = synthetic_runs(0, n_seeds=5, ps=(1.0, 0.9, 0.75, 0.5),
                          return_drop=lambda p: 0.4 if p == 0.5 else 0.0, return_sd=0.06)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ThresholdWarning)
        result = analyse(runs, FACTS, looks=2)
    summary = json.loads(json.dumps(analysis_summary(result, "exp"), allow_nan=False))  # no NaN anywhere
    assert summary["experiment"] == "exp"
    assert (summary["alpha"], summary["looks"]) == (0.05, 2)
    assert summary["alpha_per_look"] == pytest.approx(0.025) and summary["ci_level"] == pytest.approx(0.95)
    assert set(summary["margins"]) >= {"eval_return", "kl", "entropy", "variability"}
    env = summary["envs"][ENV]
    for key in ("p_star", "p_different", "stop_reason", "verdicts", "non_monotone", "open_p", "diverged",
                "windows", "seeds", "random_return", "action_dims"):
        assert key in env, key
    assert env["p_different"] == 0.5 and isinstance(env["p_star"], float)
    assert set(env["verdicts"]) == {"0.9", "0.75", "0.5"}  # p keys as f"{p:g}"
    assert env["seeds"] == {"1": 5, "0.9": 5, "0.75": 5, "0.5": 5}
    assert set(env["windows"]) == {"final", "tail", "learning"}
    for p_key, metrics in env["verdicts"].items():
        assert set(metrics) == set(STABILITY_METRICS)
        for metric, entry in metrics.items():
            entry_keys_ok(entry)
            assert entry["criterion"] in entry["criteria"]
            deciding = entry["criteria"][entry["criterion"]]
            assert (deciding["verdict"], deciding["ci"], deciding["margin"]) == \
                (entry["verdict"], entry["ci"], entry["margin"])
            for c in entry["criteria"].values():
                entry_keys_ok(c)
                assert c["window"] in ("final", "tail", "learning")
    ret = env["verdicts"]["0.5"]["eval_return"]
    assert ret["verdict"] == "different" and ret["estimate"] < -ret["margin"]
    assert ret["ci"][1] < -ret["margin"]
