"""Cost of the gradient diagnostics and of the always-on ``kl_after`` pass, run by hand (not CI).

    python benchmarks/diagnostics.py                       # both learners, CartPole-v1 and Hopper-v5 (~3 min)
    python benchmarks/diagnostics.py --learner batched --updates 10 --cases hopper

One table per learner (``--learner``, default both): ``torch``, the torch ``PPOTrainer`` of one seed (the
learner of CUDA trials), and ``batched``, the seed-batched ``SeedBatchTrainer`` that CPU trials use, with
``--seeds`` seeds (default: a study's seeds per trial), its times those of all seeds together.

For every case, two learners with the same seeds, one with ``gradient_diagnostics`` on and one with it
off, take their updates in turn (on first in even updates, off first in odd ones), so both see the same
machine load. The diagnostics draw no random numbers and move no parameter, so the two runs collect the
same rollouts and train the same networks (tests/test_gradient_diagnostics.py checks this); every update
is a matched pair. Printed, measured in this run:

- update ms without / with diagnostics (medians over updates) and their ratio (median of the per-update
  ratios); the diagnostics' own ms per update (``last_timings["diagnostics"]``);
- whole iteration (acting, GAE, update, evaluation when due) ms without / with, and their ratio;
- the whole iteration's CPU time of this process (``time.process_time``: one thread, so it is the work
  done, and other processes on the machine inflate it far less than wall time) without / with, and the
  median of the paired ratios;
- the ``kl_after`` pass (one batched no-grad actor pass over the rollout, always on) in ms, as a fraction
  of the update without diagnostics.

Torch and the seed-batched learner's BLAS run single-threaded, as a Tune trial on one CPU. Run it under
``flock -x /tmp/cpu.lock`` on the shared machine.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import load_line, load_warning  # noqa: E402

from study.spec import DEFAULT_SEEDS_PER_TRIAL  # noqa: E402
from trainables.ppo.batched import SeedBatchTrainer  # noqa: E402
from trainables.ppo.config import PPOConfig  # noqa: E402
from trainables.ppo.presets import paper_preset  # noqa: E402
from trainables.ppo.trainer import PPOTrainer  # noqa: E402

LEARNERS: tuple[str, ...] = ("torch", "batched")


@dataclass(frozen=True)
class Case:
    """One benchmark case: an environment and a subsampling fraction on the paper preset."""

    name: str
    """Short name for ``--cases``."""
    env_id: str
    """Gymnasium id."""
    p: float
    """Subsampling fraction (1.0 is vanilla PPO)."""
    updates: int
    """Default number of paired updates."""


CASES: tuple[Case, ...] = (
    Case("cartpole", "CartPole-v1", 1.0, 30),
    Case("cartpole-p0.75", "CartPole-v1", 0.75, 30),
    Case("hopper", "Hopper-v5", 1.0, 8),
    Case("hopper-p0.75", "Hopper-v5", 0.75, 8),
)


@dataclass(frozen=True)
class Paired:
    """Per-update seconds of the paired runs: update and whole iteration, without and with diagnostics."""

    update_off: list[float]
    """Update phase seconds, diagnostics off."""
    update_on: list[float]
    """Update phase seconds, diagnostics on (the diagnostics included)."""
    iteration_off: list[float]
    """Whole-iteration seconds, diagnostics off."""
    iteration_on: list[float]
    """Whole-iteration seconds, diagnostics on."""
    diagnostics: list[float]
    """The diagnostics' own seconds per update."""
    cpu_off: list[float]
    """Whole-iteration CPU seconds of this process (``time.process_time``), diagnostics off."""
    cpu_on: list[float]
    """The same, diagnostics on."""


def build(learner: str, config: PPOConfig, seeds: int) -> PPOTrainer | SeedBatchTrainer:
    """The torch trainer of ``config``, or the seed-batched learner of ``seeds`` seeds from config.seed on."""
    if learner == "torch":
        return PPOTrainer(config)
    return SeedBatchTrainer.from_seeds(config, range(config.seed, config.seed + seeds))


def paired_run(case: Case, learner: str, updates: int, seed: int, seeds: int) -> Paired:
    params = paper_preset(case.env_id, case.p) | {"seed": seed}
    params["total_steps"] = max(params["total_steps"], updates * params["rollout_steps"])
    trainers = {on: build(learner, PPOConfig(**params | {"gradient_diagnostics": on}), seeds) for on in (False, True)}
    out: dict[str, list[float]] = {k: [] for k in ("update_off", "update_on", "iteration_off", "iteration_on",
                                                  "diagnostics", "cpu_off", "cpu_on")}
    for i in range(updates):
        for on in ((True, False) if i % 2 == 0 else (False, True)):
            trainer = trainers[on]
            start, cpu_start = time.perf_counter(), time.process_time()
            trainer.train_iteration()
            elapsed = time.perf_counter() - start
            suffix = "on" if on else "off"
            out[f"cpu_{suffix}"].append(time.process_time() - cpu_start)
            out[f"update_{suffix}"].append(trainer.last_timings["update"])
            out[f"iteration_{suffix}"].append(elapsed)
            if on:
                out["diagnostics"].append(trainer.last_timings["diagnostics"])
    for trainer in trainers.values():
        trainer.close()
    return Paired(**out)


def kl_after_seconds(case: Case, learner: str, seed: int, seeds: int, repeats: int = 20) -> float:
    """Median seconds of one ``kl_after`` pass over a paper-preset rollout (of every seed, batched)."""
    trainer = build(learner, PPOConfig(**paper_preset(case.env_id, case.p) | {"seed": seed}), seeds)
    if isinstance(trainer, PPOTrainer):
        rollout, _ = trainer.collect_rollout()
        batch, _ = trainer.prepare_batch(rollout)
        run = lambda: float(trainer.kl_after(batch))  # noqa: E731
    else:
        rollouts, _ = trainer.collect_rollout()
        batch, _ = trainer.prepare_batch(rollouts)
        run = lambda: trainer._kl_after(batch, rollouts.lengths)  # noqa: E731
    run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    trainer.close()
    return statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", nargs="+", choices=[c.name for c in CASES], default=[c.name for c in CASES])
    parser.add_argument("--updates", type=int, default=None,
                        help="paired updates per case (default: " + ", ".join(f"{c.name} {c.updates}" for c in CASES) + ")")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learner", choices=LEARNERS, action="append",
                        help="torch (PPOTrainer) or batched (SeedBatchTrainer, what CPU trials use); "
                             "repeatable; default: both, one table each")
    parser.add_argument("--seeds", type=int, default=DEFAULT_SEEDS_PER_TRIAL,
                        help=f"seeds of the batched learner (default {DEFAULT_SEEDS_PER_TRIAL}, a study's seeds per trial)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch and BLAS threads (default 1, as a Tune trial on one CPU)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    # The batched learner sets its own BLAS limit per iteration (1); this one covers its kl_after timing.
    threadpool_limits(limits=args.threads, user_api="blas")
    warning = load_warning()
    if warning:
        print(warning)
    print(f"at start: {load_line()}; torch {torch.__version__}, {args.threads} thread(s), {os.cpu_count()} CPUs")
    for learner in args.learner or LEARNERS:
        what = "PPOTrainer, 1 seed" if learner == "torch" else f"SeedBatchTrainer, {args.seeds} seeds together"
        print(f"\nlearner {learner} ({what})\n")
        print("| case | updates | update ms off / on | update on/off | diagnostics ms | iteration ms off / on "
              "| iteration on/off | iteration CPU ms off / on | CPU on/off | kl_after ms | kl_after / update |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for case in (c for c in CASES if c.name in args.cases):
            n = args.updates or case.updates
            r = paired_run(case, learner, n, args.seed, args.seeds)
            kl_ms = 1e3 * kl_after_seconds(case, learner, args.seed, args.seeds)
            ms = lambda xs: 1e3 * statistics.median(xs)  # noqa: E731
            update_ratio = statistics.median(np.array(r.update_on) / np.array(r.update_off))
            iteration_ratio = statistics.median(np.array(r.iteration_on) / np.array(r.iteration_off))
            cpu_ratio = statistics.median(np.array(r.cpu_on) / np.array(r.cpu_off))
            print(f"| {case.env_id} p={case.p:g} | {n} | {ms(r.update_off):.1f} / {ms(r.update_on):.1f} | "
                  f"{update_ratio:.3f} | {ms(r.diagnostics):.1f} | {ms(r.iteration_off):.1f} / "
                  f"{ms(r.iteration_on):.1f} | {iteration_ratio:.3f} | {ms(r.cpu_off):.1f} / {ms(r.cpu_on):.1f} | "
                  f"{cpu_ratio:.3f} | {kl_ms:.2f} | {kl_ms / ms(r.update_off):.3f} |", flush=True)
    print("\nratios: medians of per-update ratios of the paired runs; ms: medians over updates")
    print(f"at end: {load_line()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
