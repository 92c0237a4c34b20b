"""Standalone PPO: ``python -m trainables.ppo ENV_ID [--method M] [--subsample-fraction P] ...``.

Uses the paper preset for the environment, p and method (``--preset none``: the PPOConfig defaults), then
the options given that set one config name (``--seed``, ``--skip-k``, ``--total-steps``,
``--gradient-diagnostics``, ``--no-truncation-bootstrap``), then every ``--set KEY=VALUE`` in order (a
config name and a JSON value, e.g. ``--set d_model=96 --set anneal_lr=true``; the last word on a key, except
env_id, method and subsample_fraction, which choose the preset's settings and are given only by their own
options). It trains with the learner a study's trial uses (``trainables.ppo.learner.make_learner``), so the
``repro.command`` tag of a study's seed run reruns that seed exactly. It prints progress, and with
``--metrics-out FILE`` writes one JSON object per update holding exactly that update's row
(docs/metrics.md): a metric not measured in the update is absent, and a non-finite value (training
diverged) is written as Python's ``json`` writes it (``NaN``, ``Infinity``, ``-Infinity``), which
``json.loads`` reads back. Exit status: 0 when the budget was spent, 2 for bad input (one ``error:``
line: a bad value, an environment that cannot be made or has unsupported spaces, an output file that
cannot be written), 3 when training diverged (the divergence is printed on stderr), 130 when interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from trainables.ppo import metrics as M
from trainables.ppo.config import METHODS, ConfigError, check_keys, default_method, field_kind, make_config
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
    parser.add_argument("--seed", type=int, metavar="S", help="default 0 (PPOConfig's)")
    parser.add_argument("--preset", choices=[*sorted(PRESETS), "none"], default="paper",
                        help="paper (faithful, default), tuned (opt-in MuJoCo normalisation) or none")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                        help="a config name and its JSON value, after the preset; repeatable")
    parser.add_argument("--gradient-diagnostics", action="store_true",
                        help="log the gradient diagnostics every update: noise scales (random minibatches, time "
                             "blocks), design effect, lag cosines of per-transition gradients")
    parser.add_argument("--no-truncation-bootstrap", action="store_true",
                        help="treat a time-limit truncation as a termination, as the author's notebooks do")
    parser.add_argument("--metrics-out", type=Path, metavar="FILE", help="write JSON lines here")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch and BLAS threads, as a trial holding that many CPUs (default 1)")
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


OWN_OPTIONS: dict[str, str] = {"env_id": "ENV_ID (the first argument)", "method": "--method",
                               "subsample_fraction": "--subsample-fraction"}
"""Config names that choose the preset's settings: they have their own options and no ``--set``."""


def parse_set(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` -> (key, value): the value read as JSON (``96``, ``true``, ``null``, ``1e-4``,
    ``"adam"``); a string-valued key also takes its plain text (``--set optimizer=adam``). Anything else
    that is not JSON (``False``, ``None``, ``1e-4x``) is a ConfigError, not a string that a bool field
    would read as true."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. --set d_model=96")
    check_keys({key: value})
    if key in OWN_OPTIONS:
        raise ConfigError(f"--set {text!r}: {key} chooses the preset's settings; give it as {OWN_OPTIONS[key]}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        if field_kind(key) == "str":
            return key, value
    hint = {"true": "true", "false": "false", "none": "null", "null": "null"}.get(value.strip().lower())
    example = f"--set {key}={hint}" if hint else "true, false, 96, 3e-4, null or \"adam\""
    raise ConfigError(f"--set {text!r}: {value!r} is not a JSON value; --set needs JSON values, e.g. {example}")


def build_params(args: argparse.Namespace) -> dict[str, object]:
    """The config names the command line gives: the preset (for the environment, p and method), then the
    options that set one config name (``--seed``, ``--skip-k``, ``--total-steps``,
    ``--gradient-diagnostics``, ``--no-truncation-bootstrap``) when given, then every ``--set`` in order,
    so that a ``--set`` wins as the module docstring says. Raises ValueError (ConfigError) for bad input."""
    if args.preset == "none":
        params = {"env_id": args.env_id, "subsample_fraction": args.subsample_fraction,
                  "method": args.method or default_method(args.subsample_fraction)}
    else:
        params = PRESETS[args.preset](args.env_id, args.subsample_fraction, args.method)
    options = {"seed": args.seed, "skip_k": args.skip_k, "total_steps": args.total_steps,
               "gradient_diagnostics": True if args.gradient_diagnostics else None,
               "truncation_bootstrap": False if args.no_truncation_bootstrap else None}
    params.update({key: value for key, value in options.items() if value is not None})
    params.update(dict(parse_set(text) for text in args.sets))
    return params


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"argument --threads: expected an integer >= 1, got {args.threads}")
    try:
        config = make_config(build_params(args))
    except ValueError as exc:  # ConfigError, or an environment without the preset
        print(f"error: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    from threadpoolctl import threadpool_limits

    from trainables.ppo.learner import make_learner

    threadpool_limits(limits=args.threads, user_api="blas")  # as a trial on that many CPUs does
    try:
        out = args.metrics_out.open("w") if args.metrics_out else None
    except OSError as exc:
        print(f"error: --metrics-out {args.metrics_out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    try:
        # The learners close the environments they made when they refuse them (e.g. a non-Box
        # observation space); here only the output file is left to close.
        learner = make_learner([config], threads=args.threads)
    except ValueError as exc:  # an unknown environment, an unsupported observation or action space
        print(f"error: {exc}", file=sys.stderr)
        if out:
            out.close()
        return 2
    start = time.perf_counter()
    try:
        while not learner.done:
            row = learner.train_iteration()[0]
            if row is None:
                break
            if out:
                out.write(row_json(row) + "\n")
                out.flush()
            if not args.quiet:
                print(progress_line(row, config.total_steps, learner.last_eval_return[0]), flush=True)
    except KeyboardInterrupt:
        print(f"interrupted at {learner.env_steps} env steps", file=sys.stderr)
        return 130
    finally:
        if out:
            out.close()
        learner.close()
    elapsed = time.perf_counter() - start
    divergence = learner.divergence[0]
    if divergence is not None:
        d = divergence
        print(f"diverged: {config.env_id} method={config.method} p={config.subsample_fraction} "
              f"seed={config.seed}: {d.metric} = {d.value} at update {d.update} ({d.env_steps} env steps)",
              file=sys.stderr)
        return EXIT_DIVERGED
    steps = learner.env_steps
    print(f"done: {config.env_id} method={config.method} p={config.subsample_fraction} seed={config.seed} "
          f"final eval_return {learner.last_eval_return[0]:.2f} after {steps} steps "
          f"in {elapsed:.0f}s ({steps / elapsed:.0f} steps/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
