"""Running statistics for the opt-in observation and reward normalisation (not in the paper)."""

from __future__ import annotations

from typing import Any

import numpy as np


class RunningMeanStd:
    """Running mean and variance of vectors of shape ``shape`` (parallel-variance update, Chan et al.)."""

    def __init__(self, shape: tuple[int, ...] = ()) -> None:
        self.mean = np.zeros(shape, dtype=np.float64)
        self.var = np.ones(shape, dtype=np.float64)
        self.count = 1e-4

    def update(self, x: np.ndarray) -> None:
        """Add one sample of shape ``shape``."""
        delta = x - self.mean
        total = self.count + 1.0
        self.mean = self.mean + delta / total
        self.var = (self.var * self.count + delta * delta * self.count / total) / total
        self.count = total

    def state_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.mean = np.array(state["mean"], dtype=np.float64)
        self.var = np.array(state["var"], dtype=np.float64)
        self.count = float(state["count"])


class ObservationNormalizer:
    """(obs - mean) / sqrt(var + eps), clipped to [-clip, clip]; updated only while training."""

    def __init__(self, shape: tuple[int, ...], clip: float = 10.0) -> None:
        self.stats = RunningMeanStd(shape)
        self.clip = clip

    def __call__(self, obs: np.ndarray, update: bool) -> np.ndarray:
        if update:
            self.stats.update(obs)
        out = (obs - self.stats.mean) / np.sqrt(self.stats.var + 1e-8)
        return np.clip(out, -self.clip, self.clip).astype(np.float32)


class RewardScaler:
    """Divides rewards by the running std of the discounted return (as gymnasium's NormalizeReward)."""

    def __init__(self, gamma: float, clip: float = 10.0) -> None:
        self.stats = RunningMeanStd(())
        self.gamma = gamma
        self.clip = clip
        self.discounted = 0.0

    def __call__(self, reward: float, episode_end: bool) -> float:
        self.discounted = self.discounted * self.gamma + reward
        self.stats.update(np.asarray(self.discounted))
        if episode_end:
            self.discounted = 0.0
        scaled = reward / float(np.sqrt(self.stats.var + 1e-8))
        return float(np.clip(scaled, -self.clip, self.clip))

    def state_dict(self) -> dict[str, Any]:
        return {"stats": self.stats.state_dict(), "discounted": self.discounted}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.stats.load_state_dict(state["stats"])
        self.discounted = float(state["discounted"])
