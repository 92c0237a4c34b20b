"""The paper's hyperparameter tables (the one place they are quoted), and opt-in presets.

Sources, named per setting in :data:`SOURCES`: the paper's Table 1 (discrete: CartPole-v1, Acrobot-v1,
LunarLander; gymnasium 1.x calls the last LunarLander-v3) and Table 2 (HalfCheetah-v5 and Hopper-v5,
one column per p), the paper's text beside Table 2 (gradient clips, entropy decay), and, for what the
paper leaves out, the author's public notebooks: discrete minibatch 96, gradient-norm clip 1.0 on both
networks, the 64-128-64 discrete networks (``d_model`` 128; Table 1's parameter counts confirm them), a
constant discrete entropy coefficient, K = 3 for Methods 1 and 2 (``PPOConfig.skip_k``'s default), an
initial log-std of -0.5 (``PPOConfig.log_std_init``). The evaluation interval is our choice: the paper
evaluates "every K training steps" without giving K. docs/method.md has the whole account.

``paper_preset(env_id, p)`` gives the faithful settings. ``tuned_preset(env_id, p)`` is an opt-in MuJoCo
variant with observation and reward normalisation (which the paper lacks); it is not the paper's method.
"""

from __future__ import annotations

from typing import Any

from trainables.ppo.config import check_fraction, default_method

DISCRETE_ENVS: tuple[str, ...] = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3")
MUJOCO_ENVS: tuple[str, ...] = ("HalfCheetah-v5", "Hopper-v5")
PAPER_ENVS: tuple[str, ...] = DISCRETE_ENVS + MUJOCO_ENVS

TABLE_1, TABLE_2, PAPER_TEXT, NOTEBOOKS, OURS = (
    "paper, Table 1", "paper, Table 2", "paper, text beside Table 2", "author's notebooks", "our choice")

# Table 1 (discrete). The p columns of one environment differ only in p.
_DISCRETE_COMMON: dict[str, Any] = {
    "rollout_steps": 1400, "optimizer": "adamw", "actor_lr": 3e-4, "critic_lr": 5e-4,
    "update_epochs": 1, "gamma": 0.99, "gae_lambda": 0.98,
    # From the author's notebooks, not the table:
    "d_model": 128, "minibatch_size": 96, "actor_max_grad_norm": 1.0, "critic_max_grad_norm": 1.0,
    "ent_coef_end": None,
}
_DISCRETE: dict[str, dict[str, Any]] = {
    "CartPole-v1": {"total_steps": 500_000, "clip_coef": 0.20, "ent_coef": 0.01},
    "Acrobot-v1": {"total_steps": 900_000, "clip_coef": 0.20, "ent_coef": 0.09},
    "LunarLander-v3": {"total_steps": 1_000_000, "clip_coef": 0.18, "ent_coef": 0.05},
}

# Table 2 (HalfCheetah-v5 and Hopper-v5, shared); the clips and the entropy decay are in the text beside it.
_MUJOCO_COMMON: dict[str, Any] = {
    "total_steps": 1_200_000, "rollout_steps": 2048, "optimizer": "adam", "actor_lr": 9e-5,
    "critic_lr": 3e-4, "minibatch_size": 256, "gamma": 0.995, "gae_lambda": 0.96,
    "actor_max_grad_norm": 0.5, "critic_max_grad_norm": 0.8, "ent_coef": 1e-4, "ent_coef_end": 0.0,
}
MUJOCO_BY_P: dict[float, dict[str, Any]] = {
    1.00: {"clip_coef": 0.18, "update_epochs": 10, "d_model": 128},
    0.85: {"clip_coef": 0.18, "update_epochs": 10, "d_model": 128},
    0.75: {"clip_coef": 0.18, "update_epochs": 8, "d_model": 96},
    0.65: {"clip_coef": 0.15, "update_epochs": 6, "d_model": 96},
}
"""The p columns of Table 2: epochs, d_model and clip change with p (a confound the paper notes)."""

EVAL_INTERVAL: dict[str, int] = {
    "CartPole-v1": 10_000, "Acrobot-v1": 10_000, "LunarLander-v3": 10_000,
    "HalfCheetah-v5": 20_480, "Hopper-v5": 20_480,
}
"""Our choice: the paper evaluates 'every K training steps' without giving K (MuJoCo: every 10 rollouts)."""

SOURCES: dict[str, dict[str, str]] = {
    "discrete": {
        "total_steps": TABLE_1, "rollout_steps": TABLE_1, "clip_coef": TABLE_1, "ent_coef": TABLE_1,
        "optimizer": TABLE_1, "actor_lr": TABLE_1, "critic_lr": TABLE_1, "update_epochs": TABLE_1,
        "gamma": TABLE_1, "gae_lambda": TABLE_1, "d_model": NOTEBOOKS, "minibatch_size": NOTEBOOKS,
        "actor_max_grad_norm": NOTEBOOKS, "critic_max_grad_norm": NOTEBOOKS, "ent_coef_end": NOTEBOOKS,
        "eval_interval": OURS,
    },
    "mujoco": {
        "total_steps": TABLE_2, "rollout_steps": TABLE_2, "clip_coef": TABLE_2, "optimizer": TABLE_2,
        "actor_lr": TABLE_2, "critic_lr": TABLE_2, "update_epochs": TABLE_2, "minibatch_size": TABLE_2,
        "d_model": TABLE_2, "gamma": TABLE_2, "gae_lambda": TABLE_2, "actor_max_grad_norm": PAPER_TEXT,
        "critic_max_grad_norm": PAPER_TEXT, "ent_coef": PAPER_TEXT, "ent_coef_end": PAPER_TEXT,
        "eval_interval": OURS,
    },
}
"""Where each tabulated setting of a paper preset comes from, per family (``env_id``, ``method`` and
``subsample_fraction`` are the caller's)."""


def nearest_column(p: float, columns: tuple[float, ...] | list[float]) -> float:
    """The tabulated p closest to ``p`` (ties go to the larger p)."""
    return min(columns, key=lambda col: (round(abs(col - p), 9), -col))


def _check(env_id: str, p: float) -> float:
    if env_id not in PAPER_ENVS:
        raise ValueError(f"no paper preset for env '{env_id}'; presets exist for {', '.join(PAPER_ENVS)}")
    return check_fraction(p)


def paper_preset(env_id: str, subsample_fraction: float = 1.0, method: str | None = None) -> dict[str, Any]:
    """The paper's settings for ``env_id`` at fraction p, as PPOConfig keyword arguments.

    ``method`` defaults to ``vanilla`` for p = 1 and ``subsample`` otherwise (``config.default_method``);
    ``steps_matched`` takes the same column as ``subsample`` at that p, ``skip_k`` and ``random_skip_k``
    the p = 1 column. For MuJoCo, a p between the table's columns takes the nearest column's epochs,
    d_model and clip (see :func:`nearest_column`).
    """
    p = _check(env_id, subsample_fraction)
    method = method or default_method(p)
    if env_id in _DISCRETE:
        params = {**_DISCRETE_COMMON, **_DISCRETE[env_id]}
    else:
        params = {**_MUJOCO_COMMON, **MUJOCO_BY_P[nearest_column(p, tuple(MUJOCO_BY_P))]}
    params.update(env_id=env_id, method=method, subsample_fraction=p,
                  eval_interval=EVAL_INTERVAL[env_id])
    return params


def tuned_preset(env_id: str, subsample_fraction: float = 1.0, method: str | None = None) -> dict[str, Any]:
    """Opt-in MuJoCo preset: the paper's settings plus observation and reward normalisation, larger
    learning rates (actor 3e-4, critic 1e-3), linear learning-rate decay, gamma 0.99 and GAE lambda 0.95
    (common practice, e.g. CleanRL's PPO). Not the paper's method; use it when the faithful preset falls
    short. Discrete envs get the paper preset.
    """
    params = paper_preset(env_id, subsample_fraction, method)
    if env_id in MUJOCO_ENVS:
        params.update(normalize_observations=True, normalize_rewards=True, anneal_lr=True,
                      actor_lr=3e-4, critic_lr=1e-3, gamma=0.99, gae_lambda=0.95)
    return params


PRESETS = {"paper": paper_preset, "tuned": tuned_preset}
"""Preset families by name, for the command line and search-space files."""
