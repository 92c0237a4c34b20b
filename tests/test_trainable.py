"""The Tune trainable: config resolution, metrics with env_steps, checkpoints through Tune's API."""

from pathlib import Path

import pytest

from trainables.ppo.config import ConfigError
from trainables.ppo.metrics import ALWAYS_PRESENT, EVAL_RETURN, METRIC_NAMES
from trainables.tune_trainable import HISTORY, PPOTrainable, resolve_config, updates_per_report


def same_values(a: dict, b: dict) -> bool:
    """Equal rows apart from the wall-time rate ``sps``."""
    return {k: v for k, v in a.items() if k != "sps"} == {k: v for k, v in b.items() if k != "sps"}


def test_resolve_applies_preset_then_companions_then_params() -> None:
    config = resolve_config({"env_id": "Hopper-v5", "subsample_fraction": 0.75, "seed": 3,
                             "companions": {"0.75": {"update_epochs": 4, "d_model": 64}, "1": {"d_model": 32}},
                             "clip_coef": 0.1})
    assert (config.method, config.update_epochs, config.d_model, config.clip_coef, config.seed) == (
        "subsample", 4, 64, 0.1, 3)
    assert config.actor_lr == 9e-5  # from the paper preset


def test_unknown_key_names_the_closest() -> None:
    with pytest.raises(ConfigError, match="unknown config key 'update_epoch'; did you mean 'update_epochs'"):
        resolve_config({"env_id": "CartPole-v1", "update_epoch": 2})
    with pytest.raises(ValueError, match="preset='paper' has no settings for env 'MountainCar-v0'"):
        resolve_config({"env_id": "MountainCar-v0"})


def test_trainable_reports_metrics_and_round_trips_a_checkpoint(tmp_path: Path) -> None:
    params = {"env_id": "CartPole-v1", "method": "subsample", "subsample_fraction": 0.75, "total_steps": 5600,
              "seed": 1, "eval_interval": 1400}
    first = PPOTrainable(config=params, storage=None)
    result = first.train()
    assert set(ALWAYS_PRESENT) <= set(result) and result["env_steps"] == 1400
    assert len(result[HISTORY]) == 1 and not result["done"]
    row = result[HISTORY][0]
    assert tuple(row) == tuple(m for m in METRIC_NAMES if m in row)  # the core's row, as it is
    checkpoint = first.save(str(tmp_path / "ckpt"))
    expected = first.train()
    second = PPOTrainable(config=params, storage=None)
    second.restore(checkpoint)
    restored = second.train()
    assert same_values(restored[HISTORY][0], expected[HISTORY][0])
    first.stop()
    second.stop()


def test_top_level_eval_return_is_the_latest_evaluation() -> None:
    # eval_interval 2800 with 1400-step updates: updates 1, 2 and 4 evaluate, update 3 does not.
    params = {"env_id": "CartPole-v1", "total_steps": 5600, "seed": 2, "eval_interval": 2800}
    trainable = PPOTrainable(config=params, storage=None)
    results = [trainable.train() for _ in range(4)]
    rows = [r[HISTORY][0] for r in results]
    assert [EVAL_RETURN in row for row in rows] == [True, True, False, True]
    assert results[2][EVAL_RETURN] == rows[1][EVAL_RETURN]  # held for ASHA between evaluations
    assert [r[EVAL_RETURN] for r in results[:2] + results[3:]] == [rows[i][EVAL_RETURN] for i in (0, 1, 3)]
    trainable.stop()


def test_report_every_steps_runs_whole_updates_per_iteration() -> None:
    assert [updates_per_report(n, 1400) for n in (0, 1, 1400, 1401, 5000)] == [1, 1, 1, 2, 4]
    params = {"env_id": "CartPole-v1", "total_steps": 7000, "seed": 0, "eval_interval": 1400,
              "report_every_steps": 2000}
    trainable = PPOTrainable(config=params, storage=None)
    first, second, last = trainable.train(), trainable.train(), trainable.train()
    # Two updates per report; the last report holds the one update left of the budget.
    assert [len(r[HISTORY]) for r in (first, second, last)] == [2, 2, 1]
    assert [row["env_steps"] for row in first[HISTORY] + second[HISTORY] + last[HISTORY]] == [
        1400, 2800, 4200, 5600, 7000]
    assert first["env_steps"] == 2800 and not second["done"] and last["done"]
    # The same run reported per update gives the same metrics: batching changes only when Tune hears.
    single = PPOTrainable(config={**params, "report_every_steps": 0}, storage=None)
    rows = [single.train()[HISTORY][0] for _ in range(5)]
    batched = first[HISTORY] + second[HISTORY] + last[HISTORY]
    assert all(same_values(a, b) for a, b in zip(rows, batched, strict=True))
    trainable.stop()
    single.stop()
