"""The Tune trainable: trial params -> seed configs, per-seed rows, checkpoints that replay their rows."""

import math
from pathlib import Path

import pytest
import torch
from ray.tune import PlacementGroupFactory

from trainables.ppo.config import ConfigError
from trainables.ppo.metrics import ENV_STEPS, EVAL_RETURN
from trainables.trial_config import resolve_config, standalone_command, trial_configs, updates_per_report
from trainables.tune_trainable import HISTORY, SCORE, PPOTrainable


def test_resolve_applies_preset_then_per_p_settings_then_params() -> None:
    config = resolve_config({"env_id": "Hopper-v5", "subsample_fraction": 0.75, "seed": 3,
                             "per_p": {"0.75": {"update_epochs": 4, "d_model": 64}, "1": {"d_model": 32}},
                             "clip_coef": 0.1})
    assert (config.method, config.update_epochs, config.d_model, config.clip_coef, config.seed) == (
        "subsample", 4, 64, 0.1, 3)
    assert config.actor_lr == 9e-5  # from the paper preset


def test_settings_p_runs_every_p_with_the_baseline_settings() -> None:
    # Table 2 changes epochs, d_model and clip with p; settings_p=1 keeps the p = 1 column: only p changes.
    table = resolve_config({"env_id": "Hopper-v5", "subsample_fraction": 0.65})
    baseline = resolve_config({"env_id": "Hopper-v5", "subsample_fraction": 0.65, "settings_p": 1.0,
                               "per_p": {"1": {"actor_lr": 1e-4}}})
    assert (table.update_epochs, table.d_model, table.clip_coef) == (6, 96, 0.15)
    assert (baseline.update_epochs, baseline.d_model, baseline.clip_coef, baseline.actor_lr) == (10, 128, 0.18, 1e-4)
    assert baseline.subsample_fraction == 0.65 and baseline.method == "subsample"


def test_method_follows_p_without_a_preset() -> None:
    config = resolve_config({"env_id": "CartPole-v1", "preset": None, "subsample_fraction": 0.75})
    assert config.method == "subsample"
    assert resolve_config({"env_id": "CartPole-v1", "preset": None}).method == "vanilla"


def test_seeds_give_one_config_per_seed() -> None:
    configs = trial_configs({"env_id": "CartPole-v1", "seeds": [4, 2, 7]})
    assert [c.seed for c in configs] == [4, 2, 7]
    assert len({c.to_dict()["actor_lr"] for c in configs}) == 1
    with pytest.raises(ConfigError, match=r"seeds=\[1, 1\] has duplicates"):
        trial_configs({"env_id": "CartPole-v1", "seeds": [1, 1]})
    with pytest.raises(ConfigError, match="give either seed=3 or seeds"):
        trial_configs({"env_id": "CartPole-v1", "seeds": [1], "seed": 3})


def test_unknown_key_names_the_closest() -> None:
    with pytest.raises(ConfigError, match="unknown config key 'update_epoch'; did you mean 'update_epochs'"):
        resolve_config({"env_id": "CartPole-v1", "update_epoch": 2})
    with pytest.raises(ValueError, match="preset='paper' has no settings for env 'MountainCar-v0'"):
        resolve_config({"env_id": "MountainCar-v0"})


def test_standalone_command_names_what_differs_from_the_preset() -> None:
    config = resolve_config({"env_id": "Hopper-v5", "subsample_fraction": 0.65, "settings_p": 1.0, "seed": 2,
                             "total_steps": 4096})
    command = standalone_command(config, "paper")
    assert command.startswith("python -m trainables.ppo Hopper-v5 --preset paper --method subsample "
                              "--subsample-fraction 0.65 --seed 2 --total-steps 4096")
    # The p = 1 column's settings differ from the p = 0.65 column the preset gives the command.
    assert "--set clip_coef=0.18" in command and "--set d_model=128" in command
    assert "--set update_epochs=10" in command and "actor_lr" not in command


PARAMS = {"env_id": "CartPole-v1", "method": "subsample", "subsample_fraction": 0.75, "total_steps": 5600,
          "seeds": [1, 2], "eval_interval": 1400}


def test_trainable_reports_per_seed_rows_and_replays_them_after_a_restore(tmp_path: Path) -> None:
    first = PPOTrainable(config=PARAMS, storage=None)
    result = first.train()
    assert result[ENV_STEPS] == 1400 and not result["done"]
    assert set(result[HISTORY]) == {"1", "2"} and all(len(rows) == 1 for rows in result[HISTORY].values())
    rows = {seed: rows[0] for seed, rows in result[HISTORY].items()}
    assert result[EVAL_RETURN] == pytest.approx((rows["1"][EVAL_RETURN] + rows["2"][EVAL_RETURN]) / 2)
    assert result[SCORE] == result[EVAL_RETURN]
    checkpoint = first.save(str(tmp_path / "ckpt"))
    expected = first.train()
    second = PPOTrainable(config=PARAMS, storage=None)
    second.restore(checkpoint)
    restored = second.train()
    # The first report after a restore repeats the checkpoint's rows, then the new update's.
    for seed in ("1", "2"):
        assert [r[ENV_STEPS] for r in restored[HISTORY][seed]] == [1400, 2800]
        new, again = expected[HISTORY][seed][0], restored[HISTORY][seed][1]
        assert {k: v for k, v in new.items() if k != "sps"} == {k: v for k, v in again.items() if k != "sps"}
    assert [r[ENV_STEPS] for r in second.train()[HISTORY]["1"]] == [4200]  # no replay after the first
    first.stop()
    second.stop()


def test_top_level_eval_return_is_the_latest_evaluation_held_between_evaluations() -> None:
    params = {"env_id": "CartPole-v1", "total_steps": 14_000, "seeds": [0, 1], "eval_interval": 4200}
    trainable = PPOTrainable(config=params, storage=None)
    results = [trainable.train() for _ in range(4)]
    evaluated = [EVAL_RETURN in r[HISTORY]["0"][0] for r in results]
    assert evaluated == [True, False, True, False]  # updates 1 and 3 (4200 steps) evaluate
    assert results[1][EVAL_RETURN] == results[0][EVAL_RETURN]  # held between evaluations
    assert results[2][EVAL_RETURN] == pytest.approx(
        (results[2][HISTORY]["0"][0][EVAL_RETURN] + results[2][HISTORY]["1"][0][EVAL_RETURN]) / 2)
    trainable.stop()


def test_report_every_steps_runs_whole_updates_per_iteration() -> None:
    assert [updates_per_report(n, 1400) for n in (0, 1, 1400, 1401, 5000)] == [1, 1, 1, 2, 4]
    params = {"env_id": "CartPole-v1", "total_steps": 7000, "seed": 0, "eval_interval": 1400,
              "report_every_steps": 2000}
    trainable = PPOTrainable(config=params, storage=None)
    first, second, last = trainable.train(), trainable.train(), trainable.train()
    # Two updates per report; the last report holds the one update left of the budget.
    batched = first[HISTORY]["0"] + second[HISTORY]["0"] + last[HISTORY]["0"]
    assert [len(r[HISTORY]["0"]) for r in (first, second, last)] == [2, 2, 1]
    assert [row[ENV_STEPS] for row in batched] == [1400, 2800, 4200, 5600, 7000]
    assert first[ENV_STEPS] == 2800 and not second["done"] and last["done"]
    # The same run reported per update gives the same rows: batching changes only when Tune hears.
    single = PPOTrainable(config={**params, "report_every_steps": 0}, storage=None)
    rows = [single.train()[HISTORY]["0"][0] for _ in range(5)]
    strip = lambda row: {k: v for k, v in row.items() if k != "sps"}  # noqa: E731
    assert [strip(r) for r in rows] == [strip(r) for r in batched]
    trainable.stop()
    single.stop()


def test_a_diverging_seed_gives_the_worst_score_and_stops_a_tune_trial() -> None:
    params = {"env_id": "CartPole-v1", "total_steps": 14_000, "seeds": [0, 1], "eval_interval": 1400,
              "actor_lr": 1e6, "critic_lr": 1e6, "stop_on_divergence": True}
    trainable = PPOTrainable(config=params, storage=None)
    for _ in range(10):
        result = trainable.train()
        if result["done"]:
            break
    assert result["done"] and result[ENV_STEPS] < 14_000
    assert result[SCORE] == -math.inf and result["divergence"]
    trainable.stop()


class TwoCpuTrainable(PPOTrainable):
    """The trainable as Tune runs it in a trial that holds two CPUs (Tune sets trial_resources)."""

    @property
    def trial_resources(self) -> PlacementGroupFactory:
        return PlacementGroupFactory([{"CPU": 2}])


def test_a_trial_uses_as_many_threads_as_cpus_it_holds() -> None:
    before = torch.get_num_threads()
    try:
        trainable = TwoCpuTrainable(config={"env_id": "CartPole-v1", "total_steps": 1400, "seeds": [0, 1]},
                                    storage=None)
        assert trainable.learner.threads == 2 and torch.get_num_threads() == 2
        trainable.stop()
        single = PPOTrainable(config={"env_id": "CartPole-v1", "total_steps": 1400}, storage=None)
        assert single.learner.threads == 1
        single.stop()
    finally:
        torch.set_num_threads(before)
