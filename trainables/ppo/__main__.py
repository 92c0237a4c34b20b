"""Standalone PPO: ``python -m trainables.ppo ENV_ID [--method M] [--subsample-fraction P] ...``.

Uses the paper preset for the environment and p, prints progress, and with ``--metrics-out FILE`` writes
one JSON object per update with DESIGN.md's metric names (NaN written as null).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

from trainables.ppo.config import METHODS, ConfigError, make_config
from trainables.ppo.presets import PAPER_ENVS, PRESETS


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m trainables.ppo", description=__doc__.split("\n")[0])
    parser.add_argument("env_id", help=f"gymnasium id; presets exist for {', '.join(PAPER_ENVS)}")
    parser.add_argument("--method", choices=METHODS, help="default: vanilla for p=1, else subsample")
    parser.add_argument("--subsample-fraction", type=float, default=1.0, metavar="P",
                        help="p in (0, 1] (default 1.0)")
    parser.add_argument("--skip-k", type=int, metavar="K", help="K for skip_k / random_skip_k")
    parser.add_argument("--total-steps", type=int, metavar="N", help="default: the preset's budget")
    parser.add_argument("--seed", type=int, default=0, metavar="S")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                        help="paper (faithful, default) or tuned (opt-in MuJoCo normalisation)")
    parser.add_argument("--metrics-out", type=Path, metavar="FILE", help="write JSON lines here")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    return parser


def _clean(value: float) -> float | None:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        params = PRESETS[args.preset](args.env_id, args.subsample_fraction, args.method)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    params["seed"] = args.seed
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
                out.write(json.dumps({k: _clean(v) for k, v in row.items()}) + "\n")
                out.flush()
            if not args.quiet:
                pct = 100.0 * row["env_steps"] / config.total_steps
                print(f"[{pct:5.1f}%] steps {int(row['env_steps']):>8d}  eval {row['eval_return']:9.2f}  "
                      f"train {row['train_return']:9.2f}  kl {row['kl']:+.4f}  ent {row['entropy']:.3f}  "
                      f"ev {row['explained_variance']:+.3f}  sps {row['sps']:7.0f}", flush=True)
    except KeyboardInterrupt:
        print(f"interrupted at {trainer.env_steps} env steps", file=sys.stderr)
        return 130
    finally:
        if out:
            out.close()
        trainer.close()
    elapsed = time.perf_counter() - start
    print(f"done: {config.env_id} method={config.method} p={config.subsample_fraction} seed={config.seed} "
          f"final eval_return {trainer.last_eval_return:.2f} after {trainer.env_steps} steps "
          f"in {elapsed:.0f}s ({trainer.env_steps / elapsed:.0f} steps/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
