"""A member of a SeedBatchTrainer computes exactly what it computes alone: bit-identical rows (every metric
but sps) in a batch of 5 and a batch of 1, for every method and option; members are independent of each
other's seeds and hyperparameters; the fast rollout loop equals the general one."""

from __future__ import annotations

import dataclasses
import math

import pytest

from trainables.ppo.batched import SeedBatchTrainer
from trainables.ppo.config import PPOConfig
from trainables.ppo.presets import paper_preset

Row = dict[str, float]

CARTPOLE = dict(rollout_steps=300, minibatch_size=64, update_epochs=2, total_steps=3000, eval_interval=600,
                eval_episodes=2)
HOPPER = paper_preset("Hopper-v5") | dict(rollout_steps=256, minibatch_size=64, update_epochs=2,
                                          total_steps=2048, eval_interval=512, eval_episodes=1)

CASES: dict[str, dict] = {
    "cartpole vanilla": CARTPOLE,
    "cartpole subsample": CARTPOLE | dict(method="subsample", subsample_fraction=0.6),
    "cartpole steps_matched": CARTPOLE | dict(method="steps_matched", subsample_fraction=0.5),
    "cartpole skip_k": CARTPOLE | dict(method="skip_k", skip_k=2),
    "cartpole random_skip_k diagnostics": CARTPOLE | dict(method="random_skip_k", skip_k=2,
                                                          gradient_diagnostics=True),
    "cartpole diagnostics no-bootstrap": CARTPOLE | dict(gradient_diagnostics=True, truncation_bootstrap=False),
    "acrobot vanilla": dict(env_id="Acrobot-v1", rollout_steps=300, minibatch_size=64, total_steps=1200,
                            eval_interval=600, eval_episodes=2),
    "acrobot normalised annealed": dict(env_id="Acrobot-v1", rollout_steps=256, minibatch_size=64,
                                        total_steps=1024, eval_interval=512, eval_episodes=1,
                                        normalize_observations=True, normalize_rewards=True, anneal_lr=True),
    "hopper vanilla": HOPPER,
    "hopper subsample diagnostics": HOPPER | dict(method="subsample", subsample_fraction=0.75,
                                                  gradient_diagnostics=True, ent_coef=0.01),
    "hopper random_skip_k normalised": HOPPER | dict(method="random_skip_k", skip_k=2,
                                                     normalize_observations=True, normalize_rewards=True),
}


def without_sps(row: Row | None) -> Row | None:
    return None if row is None else {k: v for k, v in row.items() if k != "sps"}


def run(configs: list[PPOConfig], iterations: int, general: bool = False) -> list[list[Row | None]]:
    """Rows per iteration (one list per iteration, one row per member), sps removed."""
    trainer = SeedBatchTrainer(configs)
    trainer._general_rollout = general
    out = []
    for _ in range(iterations):
        if trainer.done:
            break
        out.append([without_sps(r) for r in trainer.train_iteration()])
    trainer.close()
    return out


def member(rows: list[list[Row | None]], i: int) -> list[Row | None]:
    return [it[i] for it in rows]


def same_rows(a: list[Row | None], b: list[Row | None]) -> bool:
    """Bit-identical rows: the same keys, equal values (NaN equal to NaN)."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b):
        if (x is None) != (y is None):
            return False
        if x is None or y is None:
            continue
        if list(x) != list(y):
            return False
        if not all(x[k] == y[k] or (math.isnan(x[k]) and math.isnan(y[k])) for k in x):
            return False
    return True


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_seed_in_a_batch_of_five_equals_the_seed_alone(name: str) -> None:
    base = PPOConfig(**CASES[name])
    seeds = [3, 11, 5, 8, 2]
    batch = run([dataclasses.replace(base, seed=s) for s in seeds], iterations=4)
    alone = run([dataclasses.replace(base, seed=5)], iterations=4)
    assert len(batch) == 4
    assert same_rows(member(batch, 2), member(alone, 0))
    # The members really differ (a stuck stack would make every member equal).
    assert not same_rows(member(batch, 0), member(batch, 1))
    # Every row holds the metrics it must (the row contract is tested in test_batched_metrics.py).
    assert all("kl_after" in r and "entropy_squashed" in r for r in member(batch, 2) if r)


def test_changing_one_members_seed_or_actor_lr_leaves_the_others_unchanged() -> None:
    base = PPOConfig(**CARTPOLE)
    configs = [dataclasses.replace(base, seed=s) for s in (1, 2, 3, 4)]
    reference = run(configs, iterations=3)
    other_seed = run([*configs[:2], dataclasses.replace(configs[2], seed=99), configs[3]], iterations=3)
    other_lr = run([*configs[:2], dataclasses.replace(configs[2], actor_lr=3e-3, clip_coef=0.1), configs[3]],
                   iterations=3)
    for changed in (other_seed, other_lr):
        for i in (0, 1, 3):
            assert same_rows(member(changed, i), member(reference, i))
        assert not same_rows(member(changed, 2), member(reference, 2))


def test_per_member_hyperparameters_match_the_member_trained_alone() -> None:
    base = PPOConfig(**HOPPER)
    varied = dataclasses.replace(base, seed=4, actor_lr=3e-4, critic_lr=1e-3, clip_coef=0.25, ent_coef=0.01,
                                 ent_coef_end=None, gamma=0.97, gae_lambda=0.9, actor_max_grad_norm=0.0,
                                 critic_max_grad_norm=2.0)
    batch = run([dataclasses.replace(base, seed=1), varied, dataclasses.replace(base, seed=2)], iterations=3)
    alone = run([varied], iterations=3)
    assert same_rows(member(batch, 1), member(alone, 0))


@pytest.mark.parametrize("name", ["cartpole vanilla", "cartpole steps_matched", "hopper vanilla"])
def test_fast_rollout_loop_equals_the_general_loop(name: str) -> None:
    configs = [dataclasses.replace(PPOConfig(**CASES[name]), seed=s) for s in (0, 1, 2)]
    assert same_rows(member(run(configs, 3), 1), member(run(configs, 3, general=True), 1))
