"""A small but real learning test: seeded CartPole-v1 with the paper preset.

With this preset all three benchmark seeds reach 500 by 40,600 steps (benchmarks/learning.py); the test
gives 50,400 steps and asks for 450, and checks the policy started far below that. The steps-matched
control at p = 0.75 (every transition, Method 3's 11 steps per update) reached 500 at 50,400 steps on
seeds 0, 1 and 2 as well.
"""

import pytest

from trainables.ppo.config import make_config
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import PPOTrainer


@pytest.mark.parametrize(("p", "method", "kept"), [(1.0, None, 1400), (0.75, None, 1050), (0.75, "steps_matched", 1400)])
def test_cartpole_learns(p: float, method: str | None, kept: int) -> None:
    trainer = PPOTrainer(make_config(paper_preset("CartPole-v1", p, method) | {"total_steps": 50_400, "seed": 0}))
    rows = []
    while not trainer.done:
        rows.append(trainer.train_iteration())
    trainer.close()
    assert rows[0]["eval_return"] < 300
    assert rows[-1]["eval_return"] >= 450
    assert rows[-1]["kept_transitions"] == kept
