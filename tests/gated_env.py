"""A real CartPole that stops at a gate, for tests that interrupt a study at a point they choose.

A study of CartPole trains a seed's 15 updates in well under a second, and what a test can watch of it
comes in bursts (MLflow's logger writes every 5 s, Tune's records in batches): a clean clone's run once
saw the whole study finish between two looks. So the environment itself holds the study still.

While the file named by ``$GATED_ENV_GATE`` exists, each process' environments step on until the process
has taken the number of steps the file holds, then wait in ``step`` until the file is removed, and say so
by creating ``<gate>.blocked.<pid>`` (the pid of the blocked process: a trial worker). A process that
starts later (a trial restored after a kill) gets the same allowance from where it starts. Without the
variable, or once the file is gone, it is gymnasium's CartPole with its time limit. The id
``tests.gated_env:GatedCartPole-v0`` makes ``gymnasium.make`` import this module in a fresh process.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

GATE_VARIABLE = "GATED_ENV_GATE"
"""Environment variable naming the gate file."""
ENV_ID = "tests.gated_env:GatedCartPole-v0"

_steps = 0  # steps taken by every GatedCartPole of this process
_allowance: int | None = None  # read from the gate file at this process' first step


class GatedCartPole(CartPoleEnv):
    """CartPole whose ``step`` waits while the gate is shut and the process' allowance is spent."""

    def step(self, action: Any) -> Any:
        global _steps, _allowance
        _steps += 1
        gate = os.environ.get(GATE_VARIABLE)
        if gate:
            if _allowance is None:
                try:
                    _allowance = int(Path(gate).read_text())
                except (FileNotFoundError, ValueError):
                    _allowance = -1  # no gate when this process started: never wait
            if 0 <= _allowance < _steps and os.path.exists(gate):
                Path(f"{gate}.blocked.{os.getpid()}").touch()
                while os.path.exists(gate):
                    time.sleep(0.02)
        return super().step(action)


def shut_gate(folder: Path, steps: int) -> Path:
    """A gate in ``folder`` that lets each process take ``steps`` steps before it waits."""
    gate = folder / "gate"
    gate.write_text(str(steps))
    return gate


def wait_blocked(proc: subprocess.Popen, gate: Path, workers: int, timeout: float = 300) -> list[int]:
    """Wait until ``workers`` processes wait at ``gate`` while the study ``proc`` runs; their pids."""
    deadline = time.monotonic() + timeout
    while len(pids := blocked_pids(gate)) < workers and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    assert proc.poll() is None, "the study ended before it could be interrupted:\n" + proc.communicate()[1][-3000:]
    assert len(pids) == workers, f"{len(pids)} of {workers} trial workers reached the gate in {timeout:.0f} s"
    return pids


def blocked_pids(gate: Path) -> list[int]:
    """The processes waiting at ``gate`` (or that waited there and were killed)."""
    return sorted(int(p.name.rsplit(".", 1)[1]) for p in gate.parent.glob(f"{gate.name}.blocked.*"))


def clear_blocked(gate: Path) -> None:
    for marker in gate.parent.glob(f"{gate.name}.blocked.*"):
        marker.unlink()


if "GatedCartPole-v0" not in gym.registry:
    gym.register("GatedCartPole-v0", entry_point=GatedCartPole, max_episode_steps=500)
