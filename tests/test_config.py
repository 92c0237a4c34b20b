"""Config errors: unknown keys name the closest valid key; impossible values say what is allowed."""

import dataclasses

import numpy as np
import pytest

from trainables.ppo.config import (LOG_STD_RANGE, ConfigError, PPOConfig, evaluation_due, field_kind, make_config,
                                   minibatch_bounds, next_gap, update_indices)
from trainables.ppo.networks import LOG_STD_MAX, LOG_STD_MIN


def test_unknown_key_names_closest_valid_key() -> None:
    with pytest.raises(ConfigError, match="unknown config key 'subsample_fractoin'; did you mean 'subsample_fraction'"):
        make_config({"subsample_fractoin": 0.5})


def test_unknown_key_without_close_match_lists_valid_keys() -> None:
    with pytest.raises(ConfigError, match="unknown config key 'zzz'; valid keys are: env_id"):
        make_config({"zzz": 1})


@pytest.mark.parametrize("p", [0.0, -0.1, 1.5])
def test_p_outside_unit_interval(p: float) -> None:
    with pytest.raises(ConfigError, match=r"subsample_fraction=.* must be in \(0, 1\]"):
        PPOConfig(method="subsample", subsample_fraction=p)


def test_subsample_smaller_than_one_minibatch() -> None:
    with pytest.raises(ConfigError, match=r"floor\(0.05 \* 1400\) = 70 is smaller than minibatch_size=96"):
        PPOConfig(method="subsample", subsample_fraction=0.05)


def test_skip_k_below_one() -> None:
    with pytest.raises(ConfigError, match="skip_k=0 must be an integer >= 1"):
        PPOConfig(method="skip_k", skip_k=0)


@pytest.mark.parametrize("name", ["actor_lr", "critic_lr", "ent_coef", "clip_coef"])
def test_negative_rates(name: str) -> None:
    with pytest.raises(ConfigError, match=f"{name}=-0.1 must be a finite number >= 0"):
        PPOConfig(**{name: -0.1})


def test_p_with_vanilla_and_unknown_method() -> None:
    with pytest.raises(ConfigError, match="use method='subsample'"):
        PPOConfig(method="vanilla", subsample_fraction=0.75)
    with pytest.raises(ConfigError, match="method='dropout' is not one of vanilla, subsample"):
        PPOConfig(method="dropout")


def test_mixed_precision_needs_cuda() -> None:
    with pytest.raises(ConfigError, match="mixed_precision=True needs device='cuda'"):
        PPOConfig(mixed_precision=True)


def test_config_is_frozen_and_derived_values_are_properties() -> None:
    config = PPOConfig(method="subsample", subsample_fraction=0.75)
    assert config.kept_per_update == 1050
    assert config.num_updates == 358  # ceil(500_000 / 1400)
    with pytest.raises(AttributeError):
        config.seed = 3  # type: ignore[misc]


def test_p_applies_only_to_the_p_methods() -> None:
    with pytest.raises(ConfigError, match="subsample_fraction=0.5 only applies to method 'subsample', "
                                          "'steps_matched' or 'resampled'; method='skip_k' needs "
                                          "subsample_fraction=1.0"):
        PPOConfig(method="skip_k", subsample_fraction=0.5)
    assert PPOConfig(method="steps_matched", subsample_fraction=1.0).minibatches_per_epoch == 15


@pytest.mark.parametrize(("params", "message"), [
    ({"gamma": "abc"}, r"gamma='abc' \(str\) is not allowed: gamma must be a finite number"),
    ({"gamma": True}, r"gamma=True \(bool\) is not allowed: gamma must be a finite number"),
    ({"device": 1}, r"device=1 \(int\) is not allowed: device must be a string"),
    ({"optimizer": None}, r"optimizer=None \(NoneType\) is not allowed: optimizer must be a string"),
    ({"d_model": 64.0}, r"d_model=64.0 \(float\) is not allowed: d_model must be an integer"),
    ({"seed": False}, r"seed=False \(bool\) is not allowed: seed must be an integer"),
    ({"log_std_init": "x"}, r"log_std_init='x' \(str\) is not allowed: log_std_init must be a finite number"),
    ({"log_std_init": float("nan")}, r"log_std_init=nan \(float\) is not allowed"),
    ({"ent_coef_end": "0.0"}, r"ent_coef_end='0.0' \(str\) is not allowed: ent_coef_end must be None or a "
                              r"finite number"),
    ({"ent_coef_end": float("inf")}, r"ent_coef_end=inf \(float\) is not allowed"),
    ({"subsample_fraction": "0.5", "method": "subsample"}, r"subsample_fraction='0.5' \(str\) is not allowed"),
])
def test_wrong_types_are_config_errors_naming_field_value_and_kind(params: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        make_config(params)


@pytest.mark.parametrize("name", ["anneal_lr", "truncation_bootstrap", "gradient_diagnostics", "mixed_precision",
                                  "normalize_observations", "normalize_rewards"])
@pytest.mark.parametrize("value", ["false", "False", 0, 1, None])
def test_bool_fields_take_only_bools(name: str, value: object) -> None:
    # "false" is a truthy string: accepted, it would switch the option on.
    with pytest.raises(ConfigError, match=rf"{name}={value!r} \(\w+\) is not allowed: {name} must be true or false"):
        make_config({name: value})
    assert getattr(make_config({name: False}), name) is False


def test_every_field_has_a_kind_and_its_default_passes() -> None:
    kinds = {f.name: field_kind(f.name) for f in dataclasses.fields(PPOConfig)}
    assert set(kinds.values()) == {"bool", "int", "float", "optional_float", "str"}
    assert kinds["ent_coef_end"] == "optional_float" and kinds["method"] == "str" and kinds["seed"] == "int"
    PPOConfig()  # every default is of its field's kind


def test_log_std_init_within_the_clamp_and_seed_not_negative() -> None:
    assert LOG_STD_RANGE == (LOG_STD_MIN, LOG_STD_MAX)
    assert make_config({"log_std_init": -2}).log_std_init == -2
    with pytest.raises(ConfigError, match=r"log_std_init=-3 must be in \[-2, 2\], where the actor clamps"):
        make_config({"log_std_init": -3})
    with pytest.raises(ConfigError, match="seed=-1 must be an integer >= 0"):
        make_config({"seed": -1})


@pytest.mark.parametrize("count", [1400, 1399, 1050, 97])
@pytest.mark.parametrize("p", [0.75, 0.5, 1.0])
def test_the_minibatch_schedule_both_learners_use(count: int, p: float) -> None:
    matched = PPOConfig(method="steps_matched", subsample_fraction=p, minibatch_size=96)
    parts = np.array_split(np.arange(count), -(-int(p * count) // 96))  # ceil(floor(p n) / mb) parts
    assert minibatch_bounds(matched, count) == [(int(a[0]), int(a[-1]) + 1) for a in parts]
    plain = minibatch_bounds(PPOConfig(minibatch_size=96), count)
    assert plain[0] == (0, 96) and plain[-1][1] == count and all(b - a == 96 for a, b in plain[:-1])
    for config in (matched, PPOConfig(method="subsample", subsample_fraction=0.75), PPOConfig()):
        assert config.minibatches_per_epoch == len(minibatch_bounds(config, config.kept_per_update))


def test_the_draws_and_the_evaluation_rule_both_learners_use() -> None:
    subsample = PPOConfig(method="subsample", subsample_fraction=0.75)
    rng, replay = np.random.default_rng(3), np.random.default_rng(3)
    assert np.array_equal(update_indices(subsample, 1400, rng), np.sort(replay.choice(1400, 1050, replace=False)))
    assert np.array_equal(update_indices(PPOConfig(), 1400, rng), np.arange(1400))  # draws nothing
    assert rng.bit_generator.state == replay.bit_generator.state
    gaps = [next_gap(PPOConfig(method="random_skip_k", skip_k=3), rng) for _ in range(2000)]
    assert set(gaps) == {3, 4} and abs(np.mean(gaps) - 3.5) < 4 * 0.5 / np.sqrt(2000)
    assert next_gap(PPOConfig(method="skip_k", skip_k=3), rng) == 3
    config = PPOConfig(rollout_steps=1400, eval_interval=10_000, total_steps=30_800)
    due = [evaluation_due(config, u, (u - 1) * 1400, u * 1400) for u in range(1, 23)]
    assert [u for u, d in enumerate(due, start=1) if d] == [1, 8, 15, 22]  # first, crossing 10k/20k, last
