"""Mutation check of the analysis: plant realistic bugs in analysis/ one at a time and see which tests fail.

    python benchmarks/mutation.py                      # every mutant against the fast analysis tests
    python benchmarks/mutation.py --only no-holm       # one mutant (repeat the name for more)
    python benchmarks/mutation.py --golden             # also run the golden rebuild on the survivors
    python benchmarks/mutation.py --tests tests/test_threshold.py tests/test_calibration_shapes.py
    python benchmarks/mutation.py --list               # the mutants, checked to apply, and nothing run

Every mutant is (name, file, old text, new text): the old text must occur exactly once in the file as it
is now, or the script stops before running anything (a mutant that no longer applies is reported, never
skipped). The repository is copied once to a temporary folder (without .git, .venv and byte code); each
mutant is written into that copy only, pytest runs there (the copy's root first on sys.path, byte code
off so no stale module is read), and the file is restored. The worktree's own files are never written.

Per mutant it prints the test files with a failing test (a small pytest plugin skips the rest of a file
once one of its tests failed: which file catches it is the question, not how many of its tests). The
score is mutants caught by a test other than the golden rebuild (tests/test_results.py) over all
mutants. ``--golden`` runs tests/test_results.py's summary rebuilds on the survivors, to tell the
mutants only the golden file guards from those nothing guards. Unmutated, the selection must pass.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = "tests/test_results.py"
GOLDEN_SELECTION = ("tests/test_results.py::test_the_committed_summary_is_rebuilt_from_its_archive",)
FAST_TESTS: tuple[str, ...] = (
    "tests/test_analysis_units.py",
    "tests/test_threshold.py",
    "tests/test_threshold_defects.py",
    "tests/test_threshold_diverged.py",
    "tests/test_threshold_margins.py",
    "tests/test_threshold_power.py",
    "tests/test_threshold_summary.py",
    "tests/test_threshold_windows.py",
    "tests/test_floor_calibration.py",
    "tests/test_dose.py",
    "tests/test_schedule.py",
    "tests/test_spending.py",
    "tests/test_settle.py",
)
"""The default selection: the analysis's own tests that run in seconds, the dose-response, schedule,
spending and settleability files included (about 75 s in all on the 2-core machine). Left out: tests/test_calibration_shapes.py and tests/test_threshold_calibration.py (seeded
simulations, minutes), tests/test_report.py (a real MLflow store, minutes) and the golden rebuild."""
DESELECT: tuple[str, ...] = (
    "tests/test_threshold_margins.py::test_the_table_holds_what_the_measurement_gives",
    "tests/test_analysis_units.py::test_every_planted_bug_of_the_mutation_check_still_applies",
)
"""Always left out: the first plays 500 random episodes (9 s) and reads no analysis code a mutant changes;
the second checks that every mutant's old text is in the unmutated files, so it fails under every mutant."""


class Mutant(NamedTuple):
    name: str
    file: str
    old: str
    new: str


S, C, M, W, MO, SU, ME = ("analysis/statistics.py", "analysis/criteria.py", "analysis/margins.py",
                          "analysis/walk.py", "analysis/model.py", "analysis/summary.py", "analysis/mechanism.py")
D, SP, SE, SC = "analysis/dose.py", "analysis/spending.py", "analysis/settle.py", "analysis/schedule.py"

MUTANTS: tuple[Mutant, ...] = (
    # -- statistics.py ----------------------------------------------------------------------------------
    Mutant("tied-smaller-side-keeps-its-floored-sd", S,
           "    if tied_p and not tied_1 and x_p.size < x_1.size:\n        s_p = max(s_p, s_1)\n",
           "    if tied_p and not tied_1 and x_p.size < x_1.size:\n        s_p = s_p\n"),
    Mutant("welch-for-unequal-counts", S,
           "    if n_p != n_1:\n        return float(min(n_p, n_1) - 1)\n", ""),
    Mutant("pooled-df-for-equal-counts", S,
           "    return (var_p + var_1) ** 2 / (var_p * var_p / (n_p - 1) + var_1 * var_1 / (n_1 - 1))",
           "    return float(n_p + n_1 - 2)"),
    Mutant("no-sd-floor", S, "    return max(sd, floor)", "    return sd"),
    Mutant("difference-sign-swapped", S,
           "    d = float(np.mean(x_p) - np.mean(x_1))", "    d = float(np.mean(x_1) - np.mean(x_p))"),
    Mutant("fieller-baseline-check-dropped", S, "    if m_1 <= 0 or a <= 0:", "    if a <= 0:"),
    Mutant("fieller-baseline-variance-ignored", S,
           "    a = m_1 * m_1 - t * t * v_1", "    a = m_1 * m_1"),
    Mutant("clopper-pearson-level", S,
           "    return float(stats.beta.ppf(1.0 - alpha, k + 1, n - k))",
           "    return float(stats.beta.ppf(1.0 - alpha / 2, k + 1, n - k))"),
    Mutant("ceiling-excess-not-net-of-observed", S,
           "    return clopper_pearson_upper(k_below, n, alpha) - k_below / n",
           "    return clopper_pearson_upper(k_below, n, alpha)"),
    Mutant("decide-increase-reads-low", S,
           "        return (Verdict.EQUIVALENT if high < margin else\n                Verdict.DIFFERENT if low > margin",
           "        return (Verdict.EQUIVALENT if low < margin else\n                Verdict.DIFFERENT if low > margin"),
    Mutant("p-value-wrong-side", S,
           "        return beyond(-margin - estimate)\n    if harm is Harm.INCREASE:",
           "        return beyond(margin - estimate)\n    if harm is Harm.INCREASE:"),
    Mutant("no-holm", S, "        if p > alpha / (m - rank):", "        if p > alpha:"),
    Mutant("bonferroni-for-holm", S, "        if p > alpha / (m - rank):", "        if p > alpha / m:"),
    Mutant("holm-not-stopping", S,
           "            break\n        rejected[i] = True", "            continue\n        rejected[i] = True"),
    Mutant("tost-power-as-min", S,
           "        return max(0.0, p_low + p_high - 1.0)", "        return min(p_low, p_high)"),
    Mutant("power-two-sided-quantile", S,
           "    t_crit = t_ppf(1.0 - alpha, df)", "    t_crit = t_ppf(1.0 - alpha / 2, df)"),
    Mutant("ceiling-seeds-off-by-one", S,
           "math.floor(math.log(alpha) / math.log1p(-margin / width)) + 1)",
           "math.floor(math.log(alpha) / math.log1p(-margin / width)))"),
    Mutant("mean-ci-df", S,
           "t_ppf(0.5 + level / 2, x.size - 1)", "t_ppf(0.5 + level / 2, x.size)"),
    # -- criteria.py --------------------------------------------------------------------------------------
    Mutant("variability-without-sqrt2", C,
           "    return float(np.std(np.diff(values), ddof=1) / math.sqrt(2.0))",
           "    return float(np.std(np.diff(values), ddof=1))"),
    Mutant("variability-without-differencing", C,
           "    return float(np.std(np.diff(values), ddof=1) / math.sqrt(2.0))",
           "    return float(np.std(values, ddof=1))"),
    Mutant("window-start-open", C,
           "    keep = (steps >= span.start) & (steps <= span.end)",
           "    keep = (steps > span.start) & (steps <= span.end)"),
    Mutant("window-end-open", C,
           "    keep = (steps >= span.start) & (steps <= span.end)",
           "    keep = (steps >= span.start) & (steps < span.end)"),
    Mutant("median-for-mean", C,
           "    return (float(np.mean(values)) if values.size else math.nan), int(values.size)",
           "    return (float(np.median(values)) if values.size else math.nan), int(values.size)"),
    Mutant("diverged-seed-dropped", C, "        return random_return, 0", "        return math.nan, 0"),
    Mutant("no-ceiling-guard", C, "        low = min(low, guard)", "        low = low"),
    Mutant("cap-tolerance-dropped", C,
           "        below = int(np.sum(a < c.bound - c.tolerance))", "        below = int(np.sum(a < c.bound))"),
    Mutant("ceiling-guard-without-width", C,
           "        guard = estimate - c.width * excess", "        guard = estimate - excess"),
    Mutant("two-sided-level", C, "    level = 1.0 - 2.0 * alpha", "    level = 1.0 - alpha"),
    Mutant("min-seeds-on-one-side-only", C,
           "    if min(a.size, b.size) < MIN_SEEDS:", "    if max(a.size, b.size) < MIN_SEEDS:"),
    Mutant("swapped-ratio", C,
           "        estimate = math.log(m_p / m_1) if m_p > 0 and m_1 > 0 else math.nan",
           "        estimate = math.log(m_1 / m_p) if m_p > 0 and m_1 > 0 else math.nan"),
    Mutant("design-from-the-estimate", C,
           "            design = seeds_needed(0.0, spec.margin, e_p, e_1, spec.harm, alpha)",
           "            design = seeds_needed(estimate, spec.margin, e_p, e_1, spec.harm, alpha)"),
    Mutant("design-without-ceiling-seeds", C,
           "                design = _with_ceiling(design, spec.margin, spec.ceiling.width, alpha)\n", ""),
    Mutant("ceiling-seeds-never-raise-design", C,
           "    if design.n is not None and design.n >= at_bound:", "    if design.n is not None:"),
    Mutant("ratio-planning-sd-not-relative", C,
           "            e_p = floored_sd(a, spec.sd_floor) / m_p if m_p > 0 else math.nan",
           "            e_p = floored_sd(a, spec.sd_floor) if m_p > 0 else math.nan"),
    Mutant("deciding-criterion-first-not-worst", C,
           "    return max(same, key=lambda c: c.badness if math.isfinite(c.badness) else -math.inf)",
           "    return same[0]"),
    # -- margins.py ---------------------------------------------------------------------------------------
    Mutant("raw-level-margin-factor-not-minus-one", M,
           "            return (getattr(self, metric) - 1.0) * baseline_level if baseline_level > 0 else math.nan",
           "            return getattr(self, metric) * baseline_level if baseline_level > 0 else math.nan"),
    Mutant("return-margin-not-over-random", M,
           "        return self.eval_return * gap if gap > 0 else math.nan",
           "        return self.eval_return * baseline_final if gap > 0 else math.nan"),
    Mutant("entropy-margin-not-per-dimension", M,
           "            return self.entropy * facts.action_dims", "            return self.entropy"),
    Mutant("value-bias-margin-absolute", M,
           "                return self.value_bias * return_scale", "                return self.value_bias"),
    Mutant("factor-margin-not-log", M,
           "            return math.log(getattr(self, metric))", "            return getattr(self, metric) - 1.0"),
    # -- walk.py ------------------------------------------------------------------------------------------
    Mutant("return-harm-flipped", W,
           'CriterionSpec(EVAL_RETURN, "final_return", "final", SCALE_DIFFERENCE, Harm.DECREASE,',
           'CriterionSpec(EVAL_RETURN, "final_return", "final", SCALE_DIFFERENCE, Harm.INCREASE,'),
    Mutant("variability-harm-flipped", W,
           'metric, f"variability_{window}", window, SCALE_LOG_RATIO, Harm.INCREASE,',
           'metric, f"variability_{window}", window, SCALE_LOG_RATIO, Harm.DECREASE,'),
    Mutant("walk-not-stopping", W,
           "        if verdict_of[p] is not Verdict.EQUIVALENT:\n            return p_star, p\n        p_star = p\n",
           "        if verdict_of[p] is Verdict.EQUIVALENT:\n            p_star = p\n"),
    Mutant("per-metric-from-all-metric", W,
           "        p_star, stop = _walk(p_values, {p: verdicts[(p, metric)].verdict for p in p_values})",
           "        p_star, stop = _walk(p_values, {p: combine(verdicts[(p, m)].verdict for m in metrics)"
           " for p in p_values})"),
    Mutant("per-metric-walk-equivalent-everywhere-reads-1", W,
           "            out[metric] = MetricWalk(metric, p_star, None, None, None, reason)",
           "            out[metric] = MetricWalk(metric, BASELINE_P, None, None, None, reason)"),
    Mutant("per-metric-stop-criterion-first", W,
           "        out[metric] = MetricWalk(metric, p_star, stop, v.verdict, v.deciding.name,",
           "        out[metric] = MetricWalk(metric, p_star, stop, v.verdict, v.criteria[0].name,"),
    Mutant("kl-seeds-dropped", W,
           "                else:\n                    lvl.values[key.seed] = mean\n",
           "                elif mean > 0 or metric not in RATIO_LEVEL_METRICS:\n"
           "                    lvl.values[key.seed] = mean\n"),
    Mutant("learning-target-not-over-random", W,
           "        target = self.facts.random_return + self.windows.learning_level * (base_final - self.facts.random_return)",
           "        target = self.windows.learning_level * base_final"),
    Mutant("learning-window-to-last-reach", W,
           "            return Span(0.0, float(grid[reached[0]])), target",
           "            return Span(0.0, float(grid[reached[-1]])), target"),
    Mutant("kl-floor-in-log-units", W,
           "                level_floor = margins.resolution * raw_margin if math.isfinite(raw_margin) else 0.0",
           "                level_floor = margins.resolution * level_margin if math.isfinite(level_margin) else 0.0"),
    Mutant("no-variability-noise-floor", W,
           "math.log(max(variability(v), noise_floor, 1e-300))", "math.log(max(variability(v), 1e-300))"),
    Mutant("undecidable-kind-ignored", W,
           "    verdict = combine([c.verdict for c in decidable] + [Verdict.NOT_DECIDABLE] * len(undecided))",
           "    verdict = combine([c.verdict for c in decidable] or [Verdict.NOT_DECIDABLE])"),
    Mutant("open-p-without-baseline", W,
           "    return (BASELINE_P, env_result.stop_p)", "    return (env_result.stop_p,)"),
    # -- model.py -----------------------------------------------------------------------------------------
    Mutant("design-seeds-figure-is-plug-in", MO,
           '        return self._largest("seeds_design")', '        return self._largest("seeds_needed")'),
    Mutant("metric-seeds-needed-skips-unsettled", MO,
           "or not needed or any(s is None or s.n is None for s in needed):",
           "or not needed or all(s is None or s.n is None for s in needed):"),
    Mutant("badness-of-both-reads-low-only", MO,
           "        return max(abs(self.ci_low), abs(self.ci_high)) / self.margin",
           "        return abs(self.ci_low) / self.margin"),
    Mutant("inconclusive-outranks-insufficient", MO,
           "    Verdict.DIFFERENT, Verdict.INSUFFICIENT, Verdict.INCONCLUSIVE,",
           "    Verdict.DIFFERENT, Verdict.INCONCLUSIVE, Verdict.INSUFFICIENT,"),
    Mutant("alpha-per-look-not-split", MO,
           "        return self.alpha / self.looks", "        return self.alpha"),
    # -- summary.py, mechanism.py -------------------------------------------------------------------------
    Mutant("above-maximum-flag", SU,
           "    return n is None or n > max_seeds", "    return n is not None and n > max_seeds"),
    Mutant("mechanism-mean-of-logged-ratio", ME,
           "    if metric in POOLED and all(m in run.histories for m in POOLED[metric]):",
           "    if metric in POOLED and metric not in run.histories and all(m in run.histories for m in POOLED[metric]):"),
    Mutant("mechanism-t-over-design-effect-inverted", ME,
           "            at[T_OVER_DEFF] = Stat.of([rollout_steps / v for v in values if v > 0], level)",
           "            at[T_OVER_DEFF] = Stat.of([v / rollout_steps for v in values if v > 0], level)"),
    # The dose-response analysis, the spending, the settleability rule and the seed schedule. The first
    # two are the rules that never decide: a test whose claim is only "no false answer" passes them.
    Mutant("dose-tolerated-drop-never-found", D,
           "    tolerated = 0.0\n    for d, lo, hi in sorted(zip(doses, low, high)):",
           "    tolerated = 0.0\n    for d, lo, hi in ():"),
    Mutant("dose-different-never-found", D,
           "    found = None\n    for d, lo, hi in sorted(zip(doses, low, high), reverse=True):",
           "    found = None\n    for d, lo, hi in ():"),
    Mutant("dose-bound-is-the-point-estimate", D,
           "    curve_low = np.where(bad, -np.inf, low_from - t * sd)",
           "    curve_low = np.where(bad, -np.inf, low_from)"),
    Mutant("dose-tolerated-drop-skips-failures", D,
           "            break\n        tolerated = d", "            continue\n        tolerated = d"),
    Mutant("dose-no-plausible-shapes-guard", D, "    if guard:\n        shapes0", "    if False:\n        shapes0"),
    Mutant("dose-no-tied-cap-guard", D,
           "        tied = tied_cap_guard and bool(np.all(xs[0] >= c.bound - c.tolerance))",
           "        tied = False and bool(np.all(xs[0] >= c.bound - c.tolerance))"),
    Mutant("dose-no-floor-guard", D, "        sd = np.maximum(sd, floor_se)\n", "        sd = sd\n"),
    Mutant("dose-no-profile-guard", D, "        if profile_guard:\n            plausible = np.concatenate",
           "        if False:\n            plausible = np.concatenate"),
    Mutant("dose-crossing-from-the-bootstrap-where-guarded", D,
           "    if tied or bool(floored[at_dose[1:]].any()):", "    if False:"),
    Mutant("dose-no-ceiling-guard", D,
           "            low[i] = min(low[i], effect[i] - c.width * ceiling_excess(below, x.size, alpha))",
           "            low[i] = low[i]"),
    Mutant("dose-metric-least-restrictive", D,
           "    worst = max(decidable, key=lambda r: r.p_model)", "    worst = min(decidable, key=lambda r: r.p_model)"),
    Mutant("spending-even-split-for-all", SP, '    if spending == "even":\n        return tuple(alpha / t.size',
           '    if True:\n        return tuple(alpha / t.size'),
    Mutant("settle-everything-settleable", SE,
           "    return design.n is not None and design.n <= max_seeds", "    return True"),
    Mutant("schedule-edge-reason-names-unsettleable", SC,
           "        undecided = [c.label for c in criteria if c.settleable and c.verdicts.get(stop) in OPEN_VERDICTS]",
           "        undecided = [c.label for c in criteria if c.verdicts.get(stop) in OPEN_VERDICTS]"),
    Mutant("schedule-settle-list-ignored", SC, "    for p in plan.settle:", "    for p in ():"),
    Mutant("schedule-no-model-picks", SC,
           "    for p, text in _model_picks(criteria, tested, plan.seeds).items():", "    for p, text in {}.items():"),
)


def check(mutants: tuple[Mutant, ...]) -> None:
    """Stop unless every mutant's old text occurs exactly once in its file and the names are unique."""
    problems = []
    names = [m.name for m in mutants]
    for name in sorted({n for n in names if names.count(n) > 1}):
        problems.append(f"{name}: the name is used twice")
    for m in mutants:
        path = ROOT / m.file
        if not path.is_file():
            problems.append(f"{m.name}: {m.file} does not exist")
            continue
        count = path.read_text().count(m.old)
        if count != 1:
            problems.append(f"{m.name}: its old text occurs {count} times in {m.file} (must be exactly once)")
        if m.old == m.new:
            problems.append(f"{m.name}: old and new text are the same")
    if problems:
        sys.exit("error: mutants that do not apply (update MUTANTS in benchmarks/mutation.py):\n  "
                 + "\n  ".join(problems))


PLUGIN = '''
"""Written by benchmarks/mutation.py: records the test files with a failure, and skips the rest of a file
once one of its tests failed."""
import json, os
import pytest

_failed = {}


def _file(nodeid):
    return nodeid.split("::")[0]


def pytest_collectreport(report):
    if report.failed:
        _failed.setdefault(_file(report.nodeid) or "collection", report.nodeid)


def pytest_runtest_setup(item):
    if _file(item.nodeid) in _failed:
        pytest.skip("mutation check: this file already failed")


def pytest_runtest_logreport(report):
    if report.failed:
        _failed.setdefault(_file(report.nodeid), report.nodeid)


def pytest_sessionfinish(session, exitstatus):
    with open(os.environ["MUTATION_RESULT"], "w") as f:
        json.dump({"failed": _failed, "exitstatus": int(exitstatus)}, f)
'''


class Copy:
    """A copy of the repository to plant mutants in."""

    def __init__(self, parent: Path, index: int) -> None:
        self.root = parent / f"repo{index}"
        shutil.copytree(ROOT, self.root, symlinks=True,
                        ignore=shutil.ignore_patterns(".git", ".venv", "__pycache__", "*.pyc", ".pytest_cache",
                                                      "mlruns", "*.egg-info"))
        (self.root / "_mutation_plugin.py").write_text(PLUGIN)
        self.result = parent / f"result{index}.json"
        self.env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", MUTATION_RESULT=str(self.result),
                        RAY_AUTH_MODE="disabled")
        self.env.pop("PYTHONPATH", None)
        where = subprocess.run([sys.executable, "-c", "import analysis, records; print(analysis.__file__)"],
                               cwd=self.root, env=self.env, capture_output=True, text=True, check=True).stdout
        if not Path(where.strip()).resolve().is_relative_to(self.root.resolve()):
            sys.exit(f"error: the copy's analysis is not the one imported ({where.strip()}); run this with the "
                     "project's .venv/bin/python")

    def pytest(self, selection: list[str], deselect: list[str], timeout: float) -> tuple[dict[str, str], float]:
        """(file -> first failing test id, seconds) of one pytest run in the copy."""
        self.result.unlink(missing_ok=True)
        args = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "_mutation_plugin",
                "-o", "addopts=", *selection, *(f"--deselect={d}" for d in deselect)]
        start = time.monotonic()
        try:
            proc = subprocess.run(args, cwd=self.root, env=self.env, capture_output=True, text=True, check=False,
                                  timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"(timeout)": f"over {timeout:g} s"}, time.monotonic() - start
        seconds = time.monotonic() - start
        if not self.result.is_file():
            return {"(pytest crashed)": proc.stdout[-500:] + proc.stderr[-500:]}, seconds
        data = json.loads(self.result.read_text())
        if data["exitstatus"] not in (0, 1):  # 2 interrupted, 3 internal error, 4 usage, 5 no tests
            data["failed"].setdefault(f"(pytest exit {data['exitstatus']})", proc.stdout[-500:] + proc.stderr[-500:])
        return data["failed"], seconds

    def run_mutant(self, m: Mutant, selection: list[str], deselect: list[str],
                   timeout: float) -> tuple[dict[str, str], float]:
        path = self.root / m.file
        original = path.read_text()
        path.write_text(original.replace(m.old, m.new, 1))
        try:
            return self.pytest(selection, deselect, timeout)
        finally:
            path.write_text(original)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run only these mutants")
    parser.add_argument("--tests", nargs="+", metavar="PATH",
                        help=f"test files or node ids (default: {' '.join(FAST_TESTS)}; {' '.join(DESELECT)} is always left out)")
    parser.add_argument("--jobs", type=int, default=1, help="mutants run at once, one repository copy each (default 1)")
    parser.add_argument("--golden", action="store_true",
                        help="run the golden rebuild (tests/test_results.py) on the mutants the selection misses")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds per pytest run (default 600)")
    parser.add_argument("--show-tests", action="store_true", help="print each catching file's first failing test")
    parser.add_argument("--list", action="store_true", help="list the mutants (checked to apply) and stop")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    check(MUTANTS)
    mutants = MUTANTS
    if args.only:
        unknown = [n for n in args.only if n not in {m.name for m in MUTANTS}]
        if unknown:
            parser.error(f"unknown mutant(s) {', '.join(unknown)}; --list shows them")
        mutants = tuple(m for m in MUTANTS if m.name in args.only)
    if args.list:
        for m in mutants:
            print(f"{m.name:48s} {m.file}")
        print(f"{len(mutants)} mutants, each applies exactly once")
        return 0
    selection = list(args.tests or FAST_TESTS)
    deselect = list(DESELECT)
    missing = [t for t in selection if not (ROOT / t.split("::")[0]).exists()]
    if missing:
        parser.error(f"no such test file(s): {', '.join(missing)}")

    with tempfile.TemporaryDirectory(prefix="mutation-") as tmp:
        copies = [Copy(Path(tmp), i) for i in range(min(args.jobs, len(mutants)))]
        failed, seconds = copies[0].pytest(selection, deselect, args.timeout)
        print(f"unmutated: {' '.join(selection)} in {seconds:.0f} s")
        if failed:
            print("error: the selection fails without a mutant:\n  "
                  + "\n  ".join(f"{f}: {t}" for f, t in failed.items()), file=sys.stderr)
            return 2
        if args.golden:
            failed, seconds = copies[0].pytest(list(GOLDEN_SELECTION), [], args.timeout)
            if failed:
                print(f"error: the golden rebuild fails without a mutant: {failed}", file=sys.stderr)
                return 2

        free = list(copies)
        results: dict[str, tuple[list[str], bool, float]] = {}

        def one(m: Mutant) -> None:
            copy = free.pop()
            try:
                caught, secs = copy.run_mutant(m, selection, deselect, args.timeout)
                golden = False
                if args.golden and not caught:
                    g, more = copy.run_mutant(m, list(GOLDEN_SELECTION), [], args.timeout)
                    golden, secs = bool(g), secs + more
                results[m.name] = (sorted(caught), golden, secs)
                files = ", ".join(sorted(caught)) or ("ONLY THE GOLDEN REBUILD" if golden else "SURVIVED")
                lines = [f"{m.name:48s} {secs:5.0f} s  {files}"]
                if args.show_tests:
                    lines += [f"    {test}" for _, test in sorted(caught.items())]
                print("\n".join(lines), flush=True)
            finally:
                free.append(copy)

        with ThreadPoolExecutor(len(copies)) as pool:
            list(pool.map(one, mutants))

    caught = [n for n, (files, _, _) in results.items() if files]
    golden_only = [n for n, (files, g, _) in results.items() if not files and g]
    survived = [n for n, (files, g, _) in results.items() if not files and not g]
    print(f"\nscore: {len(caught)}/{len(results)} mutants caught by a test other than the golden rebuild"
          f" ({100.0 * len(caught) / len(results):.0f}%)")
    if args.golden:
        print(f"caught only by the golden rebuild ({len(golden_only)}): {', '.join(golden_only) or 'none'}")
    print(f"{'not caught' if args.golden else 'not caught by the selection'} ({len(survived)}): "
          f"{', '.join(survived) or 'none'}")
    return 0 if len(caught) == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
