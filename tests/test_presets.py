"""The paper presets reproduce the paper's tables, including the networks' parameter counts."""

import pytest

from trainables.ppo.config import make_config
from trainables.ppo.presets import PAPER_ENVS, paper_preset, tuned_preset
from trainables.ppo.trainer import PPOTrainer


def n_params(module) -> int:
    return sum(p.numel() for p in module.parameters())


@pytest.mark.parametrize(("env_id", "actor", "critic"), [
    ("CartPole-v1", 17_026, 16_961),
    # The paper's table prints 16,089 for Acrobot's critic; the same network as the other two
    # environments has 17,089 (6*64+64 + 64*128+128 + 128*64+64 + 64+1), so we read it as a typo.
    ("Acrobot-v1", 17_219, 17_089),
    ("LunarLander-v3", 17_412, 17_217),
])
def test_discrete_networks_have_the_papers_parameter_counts(env_id: str, actor: int, critic: int) -> None:
    trainer = PPOTrainer(make_config(paper_preset(env_id)))
    assert (n_params(trainer.actor), n_params(trainer.critic)) == (actor, critic)
    trainer.close()


def test_discrete_columns() -> None:
    cartpole = paper_preset("CartPole-v1", 0.75)
    assert cartpole["method"] == "subsample" and cartpole["subsample_fraction"] == 0.75
    assert (cartpole["total_steps"], cartpole["rollout_steps"], cartpole["clip_coef"]) == (500_000, 1400, 0.2)
    lunar = paper_preset("LunarLander-v3")
    assert (lunar["method"], lunar["clip_coef"], lunar["ent_coef"], lunar["optimizer"]) == ("vanilla", 0.18, 0.05, "adamw")
    assert paper_preset("Acrobot-v1")["ent_coef"] == 0.09


@pytest.mark.parametrize(("p", "epochs", "d_model", "clip"), [
    (1.0, 10, 128, 0.18), (0.85, 10, 128, 0.18), (0.75, 8, 96, 0.18), (0.65, 6, 96, 0.15),
    (0.7, 8, 96, 0.18),  # between columns: nearest, ties to the larger p
    (0.5, 6, 96, 0.15),
])
def test_mujoco_columns_change_with_p(p: float, epochs: int, d_model: int, clip: float) -> None:
    for env_id in ("Hopper-v5", "HalfCheetah-v5"):
        params = paper_preset(env_id, p)
        assert (params["update_epochs"], params["d_model"], params["clip_coef"]) == (epochs, d_model, clip)
        assert (params["actor_lr"], params["critic_lr"], params["gamma"], params["gae_lambda"]) == (9e-5, 3e-4, 0.995, 0.96)
        assert (params["ent_coef"], params["ent_coef_end"], params["optimizer"]) == (1e-4, 0.0, "adam")


@pytest.mark.parametrize("env_id", PAPER_ENVS)
def test_every_preset_is_a_valid_config(env_id: str) -> None:
    for p in (1.0, 0.75, 0.5):
        make_config(paper_preset(env_id, p))
        make_config(tuned_preset(env_id, p))


def test_unknown_env_preset() -> None:
    with pytest.raises(ValueError, match="no paper preset for env 'Pong-v5'; presets exist for CartPole-v1"):
        paper_preset("Pong-v5")
