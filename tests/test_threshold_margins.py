"""study.margins: declared margins from a study file, and the per-environment facts."""

from __future__ import annotations

import math

import pytest

from analysis.margins import ENV_FACTS, EnvFacts, MarginError, Margins, env_facts, measure_random_return
from trainables.ppo.metrics import CRITIC_LOSS, ENTROPY, EXPLAINED_VARIANCE, KL, VALUE_BIAS

WHERE = "hopper.py: threshold.margins"


def test_defaults_are_the_declared_ones() -> None:
    m = Margins()
    assert m.to_dict() == {"eval_return": 0.1, "kl": 1.5, "critic_loss": 1.5, "entropy": 0.05,
                           "explained_variance": 0.1, "value_bias": 0.05, "value_bias_fallback": None,
                           "variability": 1.25, "resolution": 0.1}
    facts = EnvFacts(random_return=-100.0, action_dims=3)
    assert m.return_margin(500.0, -100.0) == pytest.approx(60.0)  # 10% of the gap over random
    assert math.isnan(m.return_margin(-120.0, -100.0))  # no better than random: no margin
    assert m.level_margin(KL, facts, None) == pytest.approx(math.log(1.5))
    assert m.level_margin(CRITIC_LOSS, facts, None) == pytest.approx(math.log(1.5))
    assert m.level_margin(ENTROPY, facts, None) == pytest.approx(0.15)  # per action dimension
    assert m.level_margin(EXPLAINED_VARIANCE, facts, None) == pytest.approx(0.1)
    assert m.level_margin(VALUE_BIAS, facts, 40.0) == pytest.approx(2.0)
    assert math.isnan(m.level_margin(VALUE_BIAS, facts, None))
    assert Margins(value_bias_fallback=3.0).level_margin(VALUE_BIAS, facts, None) == 3.0
    assert m.variability_margin == pytest.approx(math.log(1.25))


def test_from_dict_reads_a_study_files_margins() -> None:
    m = Margins.from_dict({"eval_return": 0.05, "kl": 2, "value_bias_fallback": None}, WHERE)
    assert (m.eval_return, m.kl, m.value_bias_fallback, m.entropy) == (0.05, 2.0, None, 0.05)
    assert isinstance(m.kl, float)
    assert Margins.from_dict({}, WHERE) == Margins()


@pytest.mark.parametrize(("d", "message"), [
    ({"kll": 2.0}, r"^hopper\.py: threshold\.margins: unknown margin 'kll'; did you mean 'kl'\?$"),
    ({"explained_var": 0.2}, r"unknown margin 'explained_var'; did you mean 'explained_variance'\?"),
    ({"zzz": 1}, r"unknown margin 'zzz'; valid margins are: eval_return, kl, critic_loss, entropy, "
                 r"explained_variance, value_bias, value_bias_fallback, variability, resolution$"),
    ({"kl": 0.8}, r"^hopper\.py: threshold\.margins: margin 'kl' = 0\.8 is out of range: a factor > 1$"),
    ({"eval_return": 10}, r"margin 'eval_return' = 10\.0 is out of range: a fraction of the baseline's gap "
                          r"over random, strictly between 0 and 1"),
    ({"entropy": -0.1}, r"margin 'entropy' = -0\.1 is out of range: nats per action dimension, > 0"),
    ({"variability": 1.0}, r"margin 'variability' = 1\.0 is out of range: a factor > 1"),
    ({"explained_variance": "0.1"}, r"margin 'explained_variance' must be a finite number, got '0\.1'"),
    ({"value_bias": float("nan")}, r"margin 'value_bias' must be a finite number, got nan"),
    ({"critic_loss": True}, r"margin 'critic_loss' must be a finite number, got True"),
])
def test_from_dict_errors_name_the_key_and_what_is_allowed(d: dict[str, object], message: str) -> None:
    with pytest.raises(MarginError, match=message) as info:
        Margins.from_dict(d, WHERE)
    assert "\n" not in str(info.value)
    assert isinstance(info.value, ValueError)


def test_from_dict_needs_a_dict() -> None:
    with pytest.raises(MarginError, match=r"^hopper\.py: threshold\.margins: margins must be a dict of metric "
                                          r"name -> margin, got list$"):
        Margins.from_dict([("kl", 2.0)], WHERE)  # type: ignore[arg-type]


def test_the_five_studied_envs_are_in_the_table() -> None:
    assert set(ENV_FACTS) == {"CartPole-v1", "Acrobot-v1", "LunarLander-v3", "HalfCheetah-v5", "Hopper-v5"}
    assert env_facts("Hopper-v5") == EnvFacts(16.67, 3, "table")
    assert env_facts("HalfCheetah-v5").action_dims == 6
    assert env_facts("CartPole-v1").action_dims == 1


def test_the_table_holds_what_the_measurement_gives() -> None:
    # The cheap envs, measured again now exactly as benchmarks/random_returns.py does.
    for env_id in ("CartPole-v1", "Acrobot-v1"):
        measured = measure_random_return(env_id)
        assert round(measured.mean, 2) == ENV_FACTS[env_id].random_return
        assert measured.episodes == 100 and measured.action_dims == 1


def test_another_env_is_measured_at_report_time() -> None:
    facts = env_facts("MountainCar-v0")  # not in the table: 100 seeded random episodes now
    assert facts.source == "measured" and facts.action_dims == 1
    assert facts.random_return == pytest.approx(-200.0)  # random actions never reach the flag in 200 steps
    with pytest.raises(MarginError, match=r"cannot make environment 'NoSuchEnv-v0' to measure its "
                                          r"random-policy return"):
        env_facts("NoSuchEnv-v0")
    with pytest.raises(MarginError, match=r"EnvFacts.action_dims must be >= 1, got 0"):
        EnvFacts(0.0, 0)
