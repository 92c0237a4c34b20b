"""Throughput of the standalone PPO core against the raw environment, run by hand (not CI).

    python benchmarks/throughput.py                      # Hopper-v5 p=1, p=0.75, CartPole-v1 (~25 s)
    python benchmarks/throughput.py --steps 4096 --raw-seconds 0.5 --cases cartpole

For every case, measured in this run on this machine:

- raw: environment steps per second of the registered environment (``gym.make``) with random actions,
  one environment, resets included, no policy;
- train: environment steps per second of ``PPOTrainer.train_iteration()`` on the paper preset, wall
  time of whole iterations (acting, log-probs/values and GAE, update, evaluation when due);
- train/raw: the ratio of the two (DESIGN.md: benchmarks print ratios measured in one run);
- vs vanilla: train steps/s of the case divided by that of vanilla PPO (p=1) on the same environment;
- the split of the iterations' time into acting / gae / update / eval (``PPOTrainer.last_timings``), and
  the time per step of acting (environment plus policy) beside the raw environment's.

Torch runs single-threaded, as each Tune trial does on one CPU. The first iterations of training are
measured (from a fresh seed), so episodes are short; later in training evaluation episodes get longer.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import load_line, load_warning  # noqa: E402

from trainables.ppo.config import PPOConfig  # noqa: E402
from trainables.ppo.presets import paper_preset  # noqa: E402
from trainables.ppo.trainer import PPOTrainer  # noqa: E402

PHASES: tuple[str, ...] = ("acting", "gae", "update", "eval")


@dataclass(frozen=True)
class Case:
    """One benchmark case: an environment and a subsampling fraction on the paper preset."""

    name: str
    """Short name for ``--cases``."""
    env_id: str
    """Gymnasium id."""
    p: float
    """Subsampling fraction (1.0 is vanilla PPO)."""
    steps: int
    """Default training budget of the case (about 5 s on one core; ``--steps`` overrides it)."""


CASES: tuple[Case, ...] = (
    Case("hopper", "Hopper-v5", 1.0, 20_480),
    Case("hopper-p0.75", "Hopper-v5", 0.75, 20_480),
    Case("cartpole", "CartPole-v1", 1.0, 56_000),
)


@dataclass(frozen=True)
class TrainResult:
    """Training throughput of one case."""

    steps: int
    """Environment steps collected."""
    seconds: float
    """Wall time of the iterations."""
    phases: dict[str, float]
    """Seconds spent per phase of ``PPOTrainer.last_timings``, summed over the iterations."""

    @property
    def sps(self) -> float:
        """Training environment steps per second."""
        return self.steps / self.seconds


def raw_sps(env_id: str, seconds: float, seed: int = 0) -> float:
    """Random-action environment steps per second of one ``gym.make`` environment, resets included,
    stepped in chunks of 1000 until at least ``seconds`` have passed."""
    env = gym.make(env_id)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    sample, step, reset = env.action_space.sample, env.step, env.reset
    steps, start = 0, time.perf_counter()
    while steps == 0 or time.perf_counter() - start < seconds:
        for _ in range(1000):
            _, _, terminated, truncated, _ = step(sample())
            if terminated or truncated:
                reset()
        steps += 1000
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def train_sps(env_id: str, p: float, steps: int, seed: int = 0) -> TrainResult:
    """Run paper-preset training iterations until at least ``steps`` environment steps are collected."""
    params = paper_preset(env_id, p) | {"seed": seed}
    params["total_steps"] = max(params["total_steps"], steps)
    trainer = PPOTrainer(PPOConfig(**params))
    phases = dict.fromkeys(PHASES, 0.0)
    start = time.perf_counter()
    while trainer.env_steps < steps:
        trainer.train_iteration()
        for name in PHASES:
            phases[name] += trainer.last_timings[name]
    elapsed = time.perf_counter() - start
    collected = trainer.env_steps
    trainer.close()
    return TrainResult(collected, elapsed, phases)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=None,
                        help="training env steps per case, rounded up to whole rollouts (default: " +
                             ", ".join(f"{c.name} {c.steps}" for c in CASES) + ")")
    parser.add_argument("--raw-seconds", type=float, default=2.0,
                        help="seconds of random-action stepping for each raw rate (default 2)")
    parser.add_argument("--cases", nargs="+", choices=[c.name for c in CASES],
                        default=[c.name for c in CASES], help="which cases to run (default: all)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as a Tune trial)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    warning = load_warning()
    if warning:
        print(warning)
    print(f"at start: {load_line()}; torch {torch.__version__}, {args.threads} thread(s), "
          f"{os.cpu_count()} CPUs")

    chosen = [c for c in CASES if c.name in args.cases]
    raw: dict[str, float] = {}
    results: dict[str, TrainResult] = {}
    for case in chosen:
        if case.env_id not in raw:
            raw[case.env_id] = raw_sps(case.env_id, args.raw_seconds, args.seed)
        results[case.name] = train_sps(case.env_id, case.p, args.steps or case.steps, args.seed)
        r = results[case.name]
        print(f"  {case.name}: {r.steps} steps in {r.seconds:.1f}s", flush=True)

    print()
    print(f"| case | raw steps/s | train steps/s | train/raw | vs vanilla | acting | gae | update | eval "
          f"| raw us/step | acting us/step |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for case in chosen:
        r = results[case.name]
        vanilla = next((results[c.name] for c in chosen if c.env_id == case.env_id and c.p == 1.0), None)
        vs_vanilla = f"{r.sps / vanilla.sps:.2f}" if vanilla else "n/a"
        total = sum(r.phases.values())
        split = " | ".join(f"{r.phases[name] / total:.2f}" for name in PHASES)
        print(f"| {case.env_id} p={case.p:g} | {raw[case.env_id]:.0f} | {r.sps:.0f} | "
              f"{r.sps / raw[case.env_id]:.3f} | {vs_vanilla} | {split} | {1e6 / raw[case.env_id]:.1f} | "
              f"{1e6 * r.phases['acting'] / r.steps:.1f} |")
    print("\nacting..eval: fractions of the iterations' time. raw us/step: random actions, resets included; "
          "acting us/step: environment step plus policy, per training step")
    print(f"at end: {load_line()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
