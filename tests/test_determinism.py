"""Seeded and deterministic on CPU: the same config and seed give identical metrics."""

import dataclasses
import math

from trainables.ppo.config import PPOConfig
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import PPOTrainer


def run(config: PPOConfig, iterations: int) -> list[dict[str, float]]:
    trainer = PPOTrainer(config)
    rows = [trainer.train_iteration() for _ in range(iterations)]
    trainer.close()
    for row in rows:
        row.pop("sps")  # wall time
    return rows


def same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def test_same_seed_same_metrics_discrete_subsample() -> None:
    config = PPOConfig(method="subsample", subsample_fraction=0.75, total_steps=10_000, eval_interval=2800, seed=7)
    a, b = run(config, 4), run(config, 4)
    assert all(same(x[k], y[k]) for x, y in zip(a, b) for k in x)
    other = run(PPOConfig(method="subsample", subsample_fraction=0.75, total_steps=10_000, seed=8), 4)
    assert any(not same(x["kl"], y["kl"]) for x, y in zip(a, other))


def differs(a: list[dict[str, float]], b: list[dict[str, float]], keys: tuple[str, ...]) -> bool:
    """Some row of ``a`` and ``b`` differs in one of ``keys`` (each present in every row)."""
    return any(not same(x[k], y[k]) for x, y in zip(a, b) for k in keys)


def test_same_seed_same_metrics_continuous() -> None:
    params = paper_preset("Hopper-v5", 0.75) | {"rollout_steps": 512, "total_steps": 2048, "seed": 1,
                                               "eval_episodes": 1}
    a, b = run(PPOConfig(**params), 2), run(PPOConfig(**params), 2)
    assert all(same(x[k], y[k]) for x, y in zip(a, b) for k in x)
    # The control: another seed changes the training, so the equality above is not that of a seed-blind
    # run (training metrics only: the evaluation episodes' reset seeds follow the seed by design).
    other = run(PPOConfig(**params | {"seed": 2}), 2)
    assert differs(a, other, ("kl", "policy_loss", "critic_loss"))


def test_same_seed_same_metrics_steps_matched() -> None:
    config = PPOConfig(method="steps_matched", subsample_fraction=0.5, total_steps=5600, seed=9)
    a, b = run(config, 3), run(config, 3)
    assert all(same(x[k], y[k]) for x, y in zip(a, b) for k in x) and all(list(x) == list(y) for x, y in zip(a, b))
    other = run(dataclasses.replace(config, seed=10), 3)  # the control: another seed, other runs
    assert differs(a, other, ("kl", "policy_loss", "critic_loss"))
