"""A batch of one seed against the torch ``PPOTrainer`` with the same config: every metric both rows hold
agrees within a float tolerance over the first updates.

The two learners run the same algorithm with the same seeds, RNG streams, initial weights and episodes;
they differ in float arithmetic only (numpy/OpenBLAS GEMMs and hand-written gradients against torch/MKL
and autograd; torch's Adam fuses its moment update into one FMA). The first rollout is bit-identical
(acting uses the same float32 operations as ``NumpyActor``); after one update the parameters differ by a
few float32 ulps (at most 1.6e-7 on Hopper's actor, most of them not at all). From then on:

- CartPole (discrete actions) stays together as long as no sampled action flips: an action changes only
  when a uniform draw falls within ~1e-7 of a CDF boundary. Seed 0 of the paper preset agrees to better
  than 1e-5 relative for 12 updates and drifts visibly after about 15-20.
- Hopper (continuous actions) differs by ~1e-7 in every action from the second rollout on, and MuJoCo's
  contact dynamics amplify that until an episode ends at a different step; then the rollouts differ
  outright. Seed 0 of the paper preset (2048-step rollouts) agrees to 1e-5 for 2 updates and drifts in
  the third; with 512-step rollouts seeds 1 and 2 agree for 8 updates, seed 0 for 2.

Metrics compared: those present in both rows (``sps`` excepted). As the torch trainer gains metrics
(kl_after, entropy_squashed, return_mean, ...) they are compared here too. Tolerance: |a - b| <=
RTOL * max(|a|, |b|) + ATOL; kl and policy_loss are means of near-cancelling terms, whose relative
error is the largest (up to 3e-4 on Hopper in the compared window).
"""

from __future__ import annotations

import math

import pytest
import torch

from trainables.ppo.batched import SeedBatchTrainer
from trainables.ppo.config import PPOConfig
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import PPOTrainer

RTOL, ATOL = 1e-3, 1e-6


def compare(config: PPOConfig, updates: int, rtol: float = RTOL) -> int:
    """Runs both learners; asserts agreement of every shared metric; returns how many were compared."""
    torch.set_num_threads(1)
    batched, single = SeedBatchTrainer([config]), PPOTrainer(config)
    compared = 0
    try:
        for update in range(1, updates + 1):
            ours = batched.train_iteration()[0]
            theirs = single.train_iteration()
            assert ours is not None
            assert list(ours) == list(theirs), update  # the same metrics measured, in the same order
            for name, value in ours.items():
                if name == "sps" or name not in theirs:
                    continue
                other = theirs[name]
                assert math.isfinite(value), (update, name, value)
                assert abs(value - other) <= rtol * max(abs(value), abs(other)) + ATOL, (update, name, value,
                                                                                        other)
                compared += 1
            assert batched.last_eval_return[0] == pytest.approx(single.last_eval_return, rel=rtol)
    finally:
        batched.close()
        single.close()
    return compared


def test_cartpole_paper_preset_agrees_with_the_torch_trainer_for_eight_updates() -> None:
    config = PPOConfig(**paper_preset("CartPole-v1"), seed=0)
    assert compare(config, updates=8, rtol=1e-4) >= 8 * 9


def test_hopper_agrees_with_the_torch_trainer_for_six_updates() -> None:
    params = paper_preset("Hopper-v5") | dict(rollout_steps=512, eval_interval=1024, total_steps=20_480, seed=2)
    assert compare(PPOConfig(**params), updates=6) >= 6 * 9


def test_hopper_paper_preset_agrees_with_the_torch_trainer_for_two_updates() -> None:
    config = PPOConfig(**paper_preset("Hopper-v5"), seed=0)
    assert compare(config, updates=2, rtol=1e-4) >= 2 * 9


def test_subsample_steps_matched_and_random_skip_k_agree_with_the_torch_trainer() -> None:
    for method in ("subsample", "steps_matched", "random_skip_k"):
        extra = dict(subsample_fraction=0.75) if method in ("subsample", "steps_matched") else dict(skip_k=2)
        params = paper_preset("CartPole-v1") | dict(method=method, seed=1, **extra)
        assert compare(PPOConfig(**params), updates=4, rtol=1e-4) >= 4 * 9


@pytest.mark.parametrize("method", ["subsample", "resampled"])
def test_multi_epoch_hopper_subsample_and_resampled_agree_with_the_torch_trainer(method: str) -> None:
    # Paper preset at p = 0.75: 8 epochs over floor(0.75 T) transitions (Method 3: the subset drawn once
    # per update, every epoch reshuffling it; resampled: a fresh draw every epoch). A learner that drew its
    # subset at the wrong time (e.g. Method 3's subset redrawn every epoch) differs from update 1 on.
    params = paper_preset("Hopper-v5", 0.75, method) | dict(rollout_steps=512, eval_interval=1024, total_steps=20_480,
                                                            seed=2)
    assert params["update_epochs"] == 8
    assert compare(PPOConfig(**params), updates=4) >= 4 * 9


def test_gradient_diagnostics_agree_with_the_torch_trainer() -> None:
    # The torch trainer forms every per-transition gradient (vmap); the batched learner only their dot
    # products from each layer's inputs and output gradients. The same numbers, metric by metric.
    params = paper_preset("CartPole-v1", 0.75) | dict(rollout_steps=700, gradient_diagnostics=True, seed=1)
    assert compare(PPOConfig(**params), updates=3, rtol=1e-4) >= 3 * 25
    params = paper_preset("Hopper-v5", 0.75, "resampled") | dict(rollout_steps=512, eval_interval=1024,
                                                                 total_steps=20_480, gradient_diagnostics=True,
                                                                 seed=2)
    assert compare(PPOConfig(**params), updates=2) >= 2 * 25
