"""Config errors: unknown keys name the closest valid key; impossible values say what is allowed."""

import pytest

from trainables.ppo.config import ConfigError, PPOConfig, make_config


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
    with pytest.raises(ConfigError, match="subsample_fraction=0.5 only applies to method 'subsample' or "
                                          "'steps_matched'; method='skip_k' needs subsample_fraction=1.0"):
        PPOConfig(method="skip_k", subsample_fraction=0.5)
    assert PPOConfig(method="steps_matched", subsample_fraction=1.0).minibatches_per_epoch == 15
