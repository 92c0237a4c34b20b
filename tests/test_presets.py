"""The paper presets reproduce the paper's tables value by value, for every environment and every p
column, including the networks' parameter counts; every tabulated setting names its source."""

import pytest

from trainables.ppo.config import PPOConfig, make_config
from trainables.ppo.presets import (MUJOCO_ENVS, PAPER_ENVS, SOURCES, nearest_column, paper_preset,
                                    tuned_preset)
from trainables.ppo.trainer import PPOTrainer

# Table 1, transcribed here independently of presets.py: the columns of one environment differ only in p
# (and method), so every column of the table is checked against one row of values.
TABLE_1 = {
    # env: (max steps, rollout, clip, entropy coef, optimizer, actor lr, critic lr, epochs, gamma, lambda)
    "CartPole-v1": (500_000, 1400, 0.20, 0.01, "adamw", 3e-4, 5e-4, 1, 0.99, 0.98),
    "Acrobot-v1": (900_000, 1400, 0.20, 0.09, "adamw", 3e-4, 5e-4, 1, 0.99, 0.98),
    "LunarLander-v3": (1_000_000, 1400, 0.18, 0.05, "adamw", 3e-4, 5e-4, 1, 0.99, 0.98),
}
TABLE_1_COLUMNS = {  # (method, p) of each column: Pure PPO, p = ..., Skip-K, Rand-Skip
    "CartPole-v1": [("vanilla", 1.0), ("subsample", 0.75), ("skip_k", 1.0), ("random_skip_k", 1.0)],
    "Acrobot-v1": [("vanilla", 1.0), ("subsample", 0.80), ("subsample", 0.65)],
    "LunarLander-v3": [("vanilla", 1.0), ("subsample", 0.75), ("subsample", 0.65)],
}
TABLE_1_KEYS = ("total_steps", "rollout_steps", "clip_coef", "ent_coef", "optimizer", "actor_lr", "critic_lr",
                "update_epochs", "gamma", "gae_lambda")
# The author's notebooks, for what Table 1 leaves out.
NOTEBOOKS_DISCRETE = {"minibatch_size": 96, "actor_max_grad_norm": 1.0, "critic_max_grad_norm": 1.0,
                      "d_model": 128, "ent_coef_end": None}

# Table 2 (HalfCheetah-v5 and Hopper-v5 share it), one column per p, and the text beside it.
TABLE_2 = {  # p: (clip, epochs, d_model)
    1.0: (0.18, 10, 128), 0.85: (0.18, 10, 128), 0.75: (0.18, 8, 96), 0.65: (0.15, 6, 96),
}
TABLE_2_SHARED = {"total_steps": 1_200_000, "rollout_steps": 2048, "optimizer": "adam", "actor_lr": 9e-5,
                  "critic_lr": 3e-4, "minibatch_size": 256, "gamma": 0.995, "gae_lambda": 0.96,
                  "actor_max_grad_norm": 0.5, "critic_max_grad_norm": 0.8, "ent_coef": 1e-4, "ent_coef_end": 0.0}


@pytest.mark.parametrize("env_id", sorted(TABLE_1))
def test_table_1_value_by_value(env_id: str) -> None:
    for method, p in TABLE_1_COLUMNS[env_id]:
        params = paper_preset(env_id, p, method)
        assert (params["env_id"], params["method"], params["subsample_fraction"]) == (env_id, method, p)
        assert tuple(params[key] for key in TABLE_1_KEYS) == TABLE_1[env_id], (method, p)
        assert {key: params[key] for key in NOTEBOOKS_DISCRETE} == NOTEBOOKS_DISCRETE
        make_config(params)


@pytest.mark.parametrize("env_id", MUJOCO_ENVS)
@pytest.mark.parametrize("p", sorted(TABLE_2))
def test_table_2_value_by_value(env_id: str, p: float) -> None:
    params = paper_preset(env_id, p)
    assert params["method"] == ("vanilla" if p == 1.0 else "subsample")
    assert (params["clip_coef"], params["update_epochs"], params["d_model"]) == TABLE_2[p]
    assert {key: params[key] for key in TABLE_2_SHARED} == TABLE_2_SHARED
    # The steps-matched control at p takes the same column as Method 3.
    assert paper_preset(env_id, p, "steps_matched") == params | {"method": "steps_matched"}


@pytest.mark.parametrize(("env_id", "actor", "critic"), [
    ("CartPole-v1", 17_026, 16_961),
    # The paper's table prints 16,089 for Acrobot's critic; the same network as the other two
    # environments has 17,089 (6*64+64 + 64*128+128 + 128*64+64 + 64+1), so we read it as a typo.
    ("Acrobot-v1", 17_219, 17_089),
    ("LunarLander-v3", 17_412, 17_217),
])
def test_discrete_networks_have_the_papers_parameter_counts(env_id: str, actor: int, critic: int) -> None:
    trainer = PPOTrainer(make_config(paper_preset(env_id)))
    count = lambda module: sum(p.numel() for p in module.parameters())  # noqa: E731
    assert (count(trainer.actor), count(trainer.critic)) == (actor, critic)
    trainer.close()


@pytest.mark.parametrize(("p", "column"), [(0.7, 0.75), (0.8, 0.85), (0.5, 0.65), (0.9, 0.85), (0.95, 1.0)])
def test_between_columns_the_nearest_column_ties_to_the_larger_p(p: float, column: float) -> None:
    assert nearest_column(p, tuple(TABLE_2)) == column
    for env_id in MUJOCO_ENVS:
        assert (paper_preset(env_id, p)["clip_coef"], paper_preset(env_id, p)["update_epochs"],
                paper_preset(env_id, p)["d_model"]) == TABLE_2[column]


def test_every_tabulated_setting_names_its_source_and_k_is_the_notebooks() -> None:
    caller = {"env_id", "method", "subsample_fraction"}
    assert set(paper_preset("CartPole-v1")) - caller == set(SOURCES["discrete"])
    assert set(paper_preset("Hopper-v5")) - caller == set(SOURCES["mujoco"])
    assert PPOConfig.skip_k == 3 and PPOConfig.log_std_init == -0.5  # the notebooks' K and initial log-std


# The tuned preset (docs/method.md, "--preset tuned"; presets.tuned_preset): the paper's settings and, for
# MuJoCo only, observation and reward normalisation, linear learning-rate decay, a larger actor and critic
# learning rate and a shorter horizon, the common-practice values (CleanRL's PPO for MuJoCo).
TUNED_MUJOCO = {"normalize_observations": True, "normalize_rewards": True, "anneal_lr": True,
                "actor_lr": 3e-4, "critic_lr": 1e-3, "gamma": 0.99, "gae_lambda": 0.95}


@pytest.mark.parametrize("env_id", PAPER_ENVS)
def test_every_preset_is_a_valid_config(env_id: str) -> None:
    """Both presets build a PPOConfig that holds every value they give, at p = 1, a tabulated p < 1 and an
    untabulated one, for Method 3 and the steps-matched control; the tuned preset is the paper's plus
    exactly the documented changes for MuJoCo, and the paper's itself for a discrete env."""
    assert not set(TUNED_MUJOCO) & {"d_model", "update_epochs", "clip_coef", "total_steps"}
    for p in (1.0, 0.75, 0.5):
        for method in (None, "steps_matched"):
            paper, tuned = paper_preset(env_id, p, method), tuned_preset(env_id, p, method)
            for params in (paper, tuned):
                config = make_config(params).to_dict()
                assert {key: config[key] for key in params} == params, (p, method)
            expected = paper | TUNED_MUJOCO if env_id in MUJOCO_ENVS else paper
            assert tuned == expected, (p, method)
            if env_id in MUJOCO_ENVS:  # none of the changes is already the paper's value
                assert all(paper.get(key, getattr(PPOConfig, key)) != value for key, value in TUNED_MUJOCO.items())


def test_unknown_env_preset() -> None:
    with pytest.raises(ValueError, match="no paper preset for env 'Pong-v5'; presets exist for CartPole-v1"):
        paper_preset("Pong-v5")
