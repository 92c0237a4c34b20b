"""Standalone PPO: ``python -m trainables.ppo ENV_ID [--method M] [--subsample-fraction P] ...``.

Uses the paper preset for the environment and p, prints progress, and with ``--metrics-out FILE`` writes
one JSON object per update holding exactly that update's row (docs/metrics.md): a metric not measured in
the update is absent, and a non-finite value (training diverged) is written as Python's ``json`` writes
it (``NaN``, ``Infinity``, ``-Infinity``), which ``json.loads`` reads back. Exit status: 0 when the budget
was spent, 2 for bad input, 3 when training diverged (the divergence is printed on stderr), 130 when
interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from trainables.ppo import metrics as M
from trainables.ppo.config import METHODS, ConfigError, make_config
from trainables.ppo.presets import PAPER_ENVS, PRESETS

EXIT_DIVERGED = 3
"""Exit status of a run that stopped on a non-finite value."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m trainables.ppo", description=__doc__.split("\n")[0])
    parser.add_argument("env_id", help=f"gymnasium id; presets exist for {', '.join(PAPER_ENVS)}")
    parser.add_argument("--method", choices=METHODS, help="default: vanilla for p=1, else subsample")
    parser.add_argument("--subsample-fraction", type=float, default=1.0, metavar="P",
                        help="p in (0, 1] (default 1.0)")
    parser.add_argument("--skip-k", type=int, metavar="K", help="K for skip_k / random_skip_k (default 3)")
    parser.add_argument("--total-steps", type=int, metavar="N", help="default: the preset's budget")
    parser.add_argument("--seed", type=int, default=0, metavar="S")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                        help="paper (faithful, default) or tuned (opt-in MuJoCo normalisation)")
    parser.add_argument("--gradient-diagnostics", action="store_true",
                        help="log the gradient noise scale and minibatch-gradient cosines every update")
    parser.add_argument("--no-truncation-bootstrap", dest="truncation_bootstrap", action="store_false",
                        help="treat a time-limit truncation as a termination, as the author's notebooks do")
    parser.add_argument("--metrics-out", type=Path, metavar="FILE", help="write JSON lines here")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    return parser


def row_json(row: dict[str, float]) -> str:
    """One update's row as a JSON line body: its keys exactly, non-finite values kept (NaN, Infinity)."""
    return json.dumps(row, allow_nan=True)


def progress_line(row: dict[str, float], total_steps: int, last_eval_return: float) -> str:
    """A progress line; a metric absent from the row prints as '-' (eval: the latest evaluation)."""
    def field(name: str, spec: str) -> str:
        return format(row[name], spec) if name in row else "-"

    pct = 100.0 * row[M.ENV_STEPS] / total_steps
    return (f"[{pct:5.1f}%] steps {int(row[M.ENV_STEPS]):>8d}  eval {last_eval_return:9.2f}  "
            f"train {field(M.TRAIN_RETURN, '9.2f'):>9}  kl {row[M.KL]:+.4f}  kl_after {row[M.KL_AFTER]:.4f}  "
            f"ent {row[M.ENTROPY]:.3f}  ev {field(M.EXPLAINED_VARIANCE, '+.3f'):>6}  sps {row[M.SPS]:7.0f}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        params = PRESETS[args.preset](args.env_id, args.subsample_fraction, args.method)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    params.update(seed=args.seed, gradient_diagnostics=args.gradient_diagnostics,
                  truncation_bootstrap=args.truncation_bootstrap)
    if args.skip_k is not None:
        params["skip_k"] = args.skip_k
    if args.total_steps is not None:
        params["total_steps"] = args.total_steps
    try:
        config = make_config(params)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    from trainables.ppo.trainer import PPOTrainer

    trainer = PPOTrainer(config)
    out = args.metrics_out.open("w") if args.metrics_out else None
    start = time.perf_counter()
    try:
        while not trainer.done:
            row = trainer.train_iteration()
            if out:
                out.write(row_json(row) + "\n")
                out.flush()
            if not args.quiet:
                print(progress_line(row, config.total_steps, trainer.last_eval_return), flush=True)
    except KeyboardInterrupt:
        print(f"interrupted at {trainer.env_steps} env steps", file=sys.stderr)
        return 130
    finally:
        if out:
            out.close()
        trainer.close()
    elapsed = time.perf_counter() - start
    if trainer.divergence is not None:
        d = trainer.divergence
        print(f"diverged: {config.env_id} method={config.method} p={config.subsample_fraction} "
              f"seed={config.seed}: {d.metric} = {d.value} at update {d.update} ({d.env_steps} env steps)",
              file=sys.stderr)
        return EXIT_DIVERGED
    print(f"done: {config.env_id} method={config.method} p={config.subsample_fraction} seed={config.seed} "
          f"final eval_return {trainer.last_eval_return:.2f} after {trainer.env_steps} steps "
          f"in {elapsed:.0f}s ({trainer.env_steps / elapsed:.0f} steps/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
