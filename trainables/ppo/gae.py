"""Generalised advantage estimation over one full rollout (Schulman et al. 2016, arXiv:1506.02438)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class GAEResult(NamedTuple):
    """Advantages and lambda-returns (R = A + V), each of shape (T,), float64."""

    advantages: np.ndarray
    returns: np.ndarray


def compute_gae(rewards: np.ndarray, values: np.ndarray, next_values: np.ndarray,
                terminated: np.ndarray, episode_end: np.ndarray, gamma: float,
                gae_lambda: float) -> GAEResult:
    """GAE on a rollout of T transitions from one environment that runs across episode ends.

    Args (all shape (T,)):
        rewards: r_t.
        values: V(s_t).
        next_values: V of the observation that followed s_t: V(s_{t+1}), or at a time-limit
            truncation V(final observation) (not the reset observation of the next episode).
        terminated: the episode reached a terminal state at t (gymnasium's ``terminated``).
        episode_end: the episode ended at t, terminated or truncated.

    A terminal state has value 0, so termination stops the bootstrap. A time-limit truncation is not a
    property of the MDP (gymnasium docs, "Handling Time Limits"), so the TD residual bootstraps from the
    value of the final observation; only the lambda-recursion stops there, because the next transition
    belongs to another episode. The last transition of the rollout bootstraps from V(s_T).
    """
    T = rewards.shape[0]
    not_terminal = 1.0 - terminated.astype(np.float64)
    carry = 1.0 - episode_end.astype(np.float64)
    deltas = rewards + gamma * next_values * not_terminal - values
    # The backward recursion runs on Python floats (IEEE doubles, the same arithmetic as numpy float64
    # scalars), several times faster than indexing numpy arrays element by element.
    out = [0.0] * T
    last = 0.0
    decay = gamma * gae_lambda
    delta_list, carry_list = deltas.tolist(), carry.tolist()
    for t in range(T - 1, -1, -1):
        last = delta_list[t] + decay * carry_list[t] * last
        out[t] = last
    advantages = np.array(out, dtype=np.float64)
    return GAEResult(advantages, advantages + values)


def normalize(advantages: np.ndarray, eps: float = 1e-8) -> np.ndarray:
    """(A - mean) / (std + eps) over the full rollout, as Algorithm 1 does before subsampling."""
    return (advantages - advantages.mean()) / (advantages.std() + eps)
