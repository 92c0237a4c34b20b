"""The committed results of the default studies: what ``results/<env>/`` holds and the tables that sum them up.

    python -m study.results collect ENV [--work results-work] [--results results]
    python -m study.results record ENV [--results results]
    python -m study.results table [--results results]

``collect`` turns the study that ``results/reproduce.sh`` ran for ENV (its MLflow store and log under
``WORK/ENV``) into ``results/ENV/``: the run's log, load log and dry run (``run/``), the archive (``python -m records.archive``), the report made from that
archive alone (``python -m study.report --archive``: report.md, summary.json, the plots), the tune stage's
best_config.json, and record.json / record.md: the commands and git commits, the machine, each stage's and
wave's wall time, env steps and seed runs, the seeds per p, the load average while it ran and the dry
run's estimate beside the real times (an extension's too, from its own dry run: ``extension``). A study
still running or cut short is collected as far as it got (its record says so). Run it after each stage or wave, then commit.

``record`` rebuilds results/ENV's record.json and record.md from that folder alone (after a change of
what a record says). A record's ``answer_cost`` is what the threshold stage's env steps bought, wave by
wave (:func:`answer_cost`).

``table`` writes the results table from every ``results/*/summary.json`` and ``record.json`` into
``results/README.md`` and its short form into the top of ``README.md``, between the markers
``<!-- results:begin -->`` and ``<!-- results:end -->``. tests/test_results.py checks that each committed
summary.json is what its archive gives and that both tables are what ``table`` writes.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import shutil
import sys
from collections.abc import Mapping, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from analysis.model import Verdict

ENVS: dict[str, str] = {"cartpole": "CartPole-v1", "acrobot": "Acrobot-v1", "lunarlander": "LunarLander-v3",
                        "halfcheetah": "HalfCheetah-v5", "hopper": "Hopper-v5"}
"""The default studies (search_spaces/<name>.py), cheapest first."""
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
METRICS = ("kl", "entropy", "explained_variance", "value_bias", "critic_loss", "eval_return")
SHORT = {"kl": "kl", "entropy": "ent", "explained_variance": "ev", "value_bias": "vb", "critic_loss": "cl",
         "eval_return": "ret"}
PAPER_P = "0.75"
SAID_ORDER = tuple(v.value for v in Verdict)
"""The order a paragraph names the verdicts at one p in (the Verdict enum's: equivalent, different, ...),
whichever metric comes first."""
# The p values the paper ran per environment besides vanilla (its hyperparameter tables; curves only, 5
# seeds). On the MuJoCo pair it also lowered epochs and width with p; the default studies keep the p = 1
# settings at every p, so a verdict there is about p alone.
PAPER_TRIED = {"CartPole-v1": ("0.75",), "Acrobot-v1": ("0.8", "0.65"), "LunarLander-v3": ("0.75", "0.65"),
               "HalfCheetah-v5": ("0.85", "0.75", "0.65"), "Hopper-v5": ("0.85", "0.75", "0.65")}
PAPER_LOWERED_SETTINGS = ("HalfCheetah-v5", "Hopper-v5")
STAMP = re.compile(r"^(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ) (.*)$")


class ResultsError(ValueError):
    """Bad input to collect or table; the message says what to fix."""


# -- collect --------------------------------------------------------------------------------------------

def _time(text: str) -> float:
    return datetime.strptime(text, "%Y-%m-%dT%H:%M:%SZ").replace(tzinfo=timezone.utc).timestamp()


def read_log(path: Path) -> dict[str, Any]:
    """The sessions of a study in results/reproduce.sh's log: each one's command, git commit, start, end
    and exit status (None: it was still running or was killed)."""
    sessions: list[dict[str, Any]] = []
    if not path.is_file():
        return {"sessions": sessions}
    for line in path.read_text().splitlines():
        m = STAMP.match(line)
        if not m:
            continue
        stamp, text = m.groups()
        if text.startswith("command: "):
            sessions.append({"command": text[len("command: "):].strip(), "start": stamp, "end": stamp, "exit": None})
        elif sessions:
            sessions[-1]["end"] = stamp
            if text.startswith("git: "):
                sessions[-1]["git"] = text[len("git: "):].strip()
            elif text.startswith("exit: "):
                sessions[-1]["exit"] = int(text[len("exit: "):])
    for s in sessions:
        s["wall_time_s"] = _time(s["end"]) - _time(s["start"])
    return {"sessions": sessions}


def read_load(path: Path) -> dict[str, float] | None:
    """Mean and largest one-minute load average logged while the study ran (None: none logged)."""
    if not path.is_file():
        return None
    loads = [float(m.group(2).split()[1]) for m in map(STAMP.match, path.read_text().splitlines())
             if m and m.group(2).startswith("load ")]
    return {"mean": round(sum(loads) / len(loads), 2), "max": max(loads), "samples": len(loads)} if loads else None


DURATION = re.compile(r"about ([\d.]+) (s|min|h)\b")


def _seconds(text: str) -> float | None:
    m = DURATION.search(text)
    return None if m is None else float(m.group(1)) * {"s": 1, "min": 60, "h": 3600}[m.group(2)]


def read_dry_run(path: Path) -> dict[str, Any] | None:
    """The dry run's estimate saved before the study ran (``study.run --dry-run`` output)."""
    if not path.is_file():
        return None
    lines = path.read_text().splitlines()
    out: dict[str, Any] = {"text": [ln.strip() for ln in lines if "estimate" in ln or "about" in ln or
                                    ln.startswith("measured")]}
    for ln in lines:
        ln = ln.strip()
        if ln.startswith("stage tune:"):
            out["tune_s"] = _seconds(ln)
        elif ln.startswith("stage threshold:"):
            out["first_wave_s"] = _seconds(ln)
        elif ln.startswith("rate model:"):
            m = re.search(r"= ([-\d.e+]+) \+ ([-\d.e+]+) x", ln)
            if m:
                out["model"] = [float(m.group(1)), float(m.group(2))]
        m = re.search(r"^first wave (\d+) seed runs", ln)
        if m:
            out["first_wave_seed_runs"] = int(m.group(1))
        m = re.search(r"(\d+) trial\(s\) at a time", ln)
        if m:
            out["slots"] = int(m.group(1))
    return out


RUN_FILES = ("log.txt", "load.log", "dry_run.txt", "dry_run_extend.txt")
"""The run's own text files results/ENV/run/ keeps, in study_record's argument order (log, load, dry run,
the extension's dry run)."""


def _millions(text: str) -> float:
    return float(text.replace(",", "")) * 1e6


def read_dry_run_extend(path: Path) -> dict[str, Any] | None:
    """The dry run saved before an extension's first session (results/reproduce.sh's dry_run_extend.txt):
    the threshold stage's budget, what it had spent, the measured rate and what every settleable p would
    take; the planned extension is the smaller of that and what the budget leaves, priced at the rate."""
    if not path.is_file():
        return None
    text = path.read_text()
    out: dict[str, Any] = {}
    for key, pattern, conv in (("budget_env_steps", r"budget: ([\d.,]+)M env steps for the whole stage", _millions),
                               ("spent_env_steps", r"spent so far ([\d.,]+)M", _millions),
                               ("rate_env_steps_per_s", r"rate: ([\d,]+) env steps/s",
                                lambda x: float(x.replace(",", ""))),
                               ("settleable_env_steps", r"every settleable p: \d+ seed runs, ([\d.,]+)M env steps",
                                _millions)):
        m = re.search(pattern, text)
        out[key] = conv(m.group(1)) if m else None
    left = (out["budget_env_steps"] - out["spent_env_steps"]
            if out["budget_env_steps"] is not None and out["spent_env_steps"] is not None else None)
    wants = [x for x in (left, out["settleable_env_steps"]) if x is not None]
    out["planned_env_steps"] = max(0.0, min(wants)) if wants else None
    rate = out["rate_env_steps_per_s"]
    out["planned_s"] = out["planned_env_steps"] / rate if out["planned_env_steps"] is not None and rate else None
    return out


def first_wave_at_chosen(dry: Mapping[str, Any], source: Any, wave: Mapping[str, Any]) -> float | None:
    """The dry run's rate model (a + b x cost) applied to the first wave as it ran, at the settings the tune
    stage chose (from a p = 1 seed run's params): the estimate the real first wave is compared with, so
    that the ratio measures the estimate's error and not the tune stage's choice. The whole wave as the dry
    run planned it, so that a wave still running is not priced at the seed runs it has started."""
    from records import names as N
    from study.stages.tune import config_cost

    if "model" not in dry or not wave.get("seed_runs"):
        return None
    runs = [r for r in source.runs if r.tags.get(N.TAG_ROLE) == N.ROLE_TRIAL
            and r.tags.get(N.TAG_STAGE) == N.STAGE_THRESHOLD and r.params.get("subsample_fraction") in ("1", "1.0")]
    stage = next((r for r in source.runs if r.tags.get(N.TAG_ROLE) == N.ROLE_STAGE
                  and r.tags.get(N.TAG_STAGE) == N.STAGE_THRESHOLD), None)
    if not runs or stage is None:
        return None
    params = runs[0].params
    cost = config_cost({k: float(params[k]) for k in ("d_model", "update_epochs") if k in params})
    per_trial = int(stage.params.get("seeds_per_trial", 1))
    budget = float(stage.params.get("budget_steps", 0))
    seed_runs = dry.get("first_wave_seed_runs", wave["seed_runs"])
    trials = -(-seed_runs // per_trial)
    a, b = dry["model"]
    return seed_runs * budget * (a + b * cost) / min(dry.get("slots", 1), trials)


def _machine() -> dict[str, Any]:
    cpu = "unknown"
    info = Path("/proc/cpuinfo")
    if info.is_file():
        for line in info.read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    memory = None
    meminfo = Path("/proc/meminfo")
    if meminfo.is_file():
        for line in meminfo.read_text().splitlines():
            if line.startswith("MemTotal:"):
                memory = round(int(line.split()[1]) / 2**20, 1)
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": memory, "python": platform.python_version(),
            "system": f"{platform.system()} {platform.release()}"}


def study_record(archive: Path, summary: Mapping[str, Any], log: Path | None, load: Path | None,
                 dry_run: Path | None, dry_run_extend: Path | None = None) -> dict[str, Any]:
    """record.json's content (module docstring) from the archive, the report's summary and the run's files;
    with an extension's dry run, ``extension``: its estimate beside the waves and sessions it added."""
    from records import names as N
    from records.archive import PARENT, ArchiveRunSource, read_archive

    manifest, tables = read_archive(archive)
    source = ArchiveRunSource(archive)
    runs = {r["run_id"]: r for r in tables["runs"]}
    trials = [r for r in source.runs if r.tags.get(N.TAG_ROLE) == N.ROLE_TRIAL]
    by_id = {r.run_id: r for r in trials}

    def steps_of(run_id: str) -> float:
        steps, values = source.history(run_id, "env_steps")
        return float(values.max()) if values.size else 0.0

    logged = read_log(log) if log is not None else {"sessions": []}
    windows = [(_time(s["start"]), _time(s["end"])) for s in logged["sessions"]]

    def within(start_ms: float, end_ms: float) -> float:
        """Seconds of [start, end] that fall inside the logged sessions (a study continued in a later
        session does not count the time between them); all of it without a log."""
        start, end = start_ms / 1000, end_ms / 1000
        if not windows:
            return end - start
        return sum(max(0.0, min(end, b) - max(start, a)) for a, b in windows)

    def first_start(ids: Sequence[str]) -> float:
        starts = [runs[i]["start_time"] for i in ids if runs[i]["start_time"]]
        return min(starts) if starts else math.inf

    def span(ids: Sequence[str]) -> dict[str, Any]:
        start = first_start(ids)
        ends = [runs[i]["end_time"] for i in ids if runs[i]["end_time"] and not math.isnan(runs[i]["end_time"])]
        finished = sum(1 for i in ids if runs[i]["status"] != "RUNNING")
        wall = within(start, max(ends)) if math.isfinite(start) and ends else None
        # Core-seconds the trials used: a trial holds one core and trains seeds_per_trial seed runs together.
        busy = sum(within(runs[i]["start_time"], runs[i]["end_time"]) for i in ids
                   if runs[i]["start_time"] and runs[i]["end_time"] and not math.isnan(runs[i]["end_time"]))
        idle = None if not wall else round(max(0.0, 1 - busy / per_trial / (wall * cores)), 3)
        return {"seed_runs": len(ids), "finished_seed_runs": finished,
                "wall_time_s": round(wall, 1) if wall is not None else None, "core_idle_share": idle,
                "env_steps": sum(steps_of(i) for i in ids)}

    cores = os.cpu_count() or 1
    per_trial = 1
    for r in source.runs:
        if r.tags.get(N.TAG_ROLE) == N.ROLE_STAGE and r.params.get("seeds_per_trial"):
            per_trial = int(r.params["seeds_per_trial"])
    stages = []
    wave_starts: list[float] = []
    for stage in manifest["study"]["stages"]:
        ids = [r.run_id for r in trials if r.tags.get(PARENT) == stage["run_id"]]
        entry = {"stage": stage["stage"], "status": stage["state_status"], **span(ids)}
        if stage["stage"] == N.STAGE_THRESHOLD:
            waves = []
            for k, wave in enumerate(stage["waves"]):
                cells = {(float(t["p"]), int(s)) for t in wave["trials"] for s in t["seeds"]}
                wave_ids = [i for i in ids if (float(by_id[i].tags.get(N.TAG_P, "nan")),
                                               int(float(by_id[i].tags.get(N.TAG_SEED, "-1")))) in cells]
                seeds = sorted({s for _, s in cells})
                waves.append({"wave": k + 1, "status": wave["status"], "p": sorted({p for p, _ in cells}, reverse=True),
                              "seeds": [seeds[0], seeds[-1]] if seeds else [], **span(wave_ids)})
                wave_starts.append(first_start(wave_ids))
            entry["waves"] = waves
        stages.append(entry)
    env = next(iter(summary["envs"].values()), {})
    dry = read_dry_run(dry_run) if dry_run is not None else None
    waves = next((st.get("waves") for st in stages if st["stage"] == N.STAGE_THRESHOLD), None)
    if dry and waves:
        dry["first_wave_at_chosen_s"] = first_wave_at_chosen(dry, source, waves[0])
    threshold_stage = next((st for st in manifest["study"]["stages"] if st["stage"] == N.STAGE_THRESHOLD), None)
    cost = (answer_cost(source, threshold_stage["waves"], [w["env_steps"] for w in waves])
            if summary.get("envs") and threshold_stage and waves else None)
    record = {
        "experiment": manifest["experiment"]["name"],
        "env_id": next(iter(summary["envs"]), None) or ENVS.get(manifest["experiment"]["name"]),
        "study_file": f"search_spaces/{manifest['experiment']['name']}.py",
        **logged,
        "machine": _machine(),
        "packages": manifest.get("package_versions", {}),
        "stages": stages,
        "env_steps": sum(s["env_steps"] for s in stages),
        "seeds_per_p": env.get("seeds", {}),
        "load_average": read_load(load) if load is not None else None,
        "dry_run": dry,
        "answer_cost": cost,
        "archive": {"bytes": sum(p.stat().st_size for p in archive.rglob("*") if p.is_file()),
                    "metric_points": manifest["tables"]["metrics"]["rows"], "runs": manifest["tables"]["runs"]["rows"]},
    }
    sessions = record["sessions"]
    record["wall_time_s"] = sum(s["wall_time_s"] for s in sessions) if sessions else None
    busy = sum(st["wall_time_s"] * cores * (1 - st["core_idle_share"]) for st in stages
               if st["wall_time_s"] and st["core_idle_share"] is not None)
    record["core_idle_share"] = round(1 - busy / (record["wall_time_s"] * cores), 3) if record["wall_time_s"] else None
    record["complete"] = bool(sessions) and sessions[-1]["exit"] == 0 and all(
        s["status"] == "finished" for s in stages)
    extend = read_dry_run_extend(dry_run_extend) if dry_run_extend is not None else None
    extended = [s for s in sessions if "--extend" in s["command"]]
    if extend is not None and extended and waves:
        # The waves the extension added: those whose first seed run started in or after its first session.
        since = _time(extended[0]["start"]) * 1000
        added = [w for w, start in zip(waves, wave_starts) if start >= since]
        record["extension"] = {
            "estimate": extend, "waves": [w["wave"] for w in added],
            "env_steps": sum(w["env_steps"] for w in added),
            "wall_time_s": sum(s["wall_time_s"] for s in extended), "sessions": len(extended)}
    return record


COST_P = 0.75
"""The p whose decided criteria the cost of an answer counts (the paper's claim)."""


def _located(low: float | None, high: float | None) -> dict[str, Any]:
    """A located interval (low, high] of the threshold and its width; low None (nothing shown different)
    counts as 0 (the threshold may lie anywhere below high), high None as not located."""
    return {"interval": [low, high], "width": None if high is None else round(high - (low or 0.0), 6)}


def answer_cost(source: Any, waves: Sequence[Mapping[str, Any]], steps: Sequence[float]) -> list[dict[str, Any]]:
    """What the threshold stage's env steps bought, wave by wave: the runs of waves 1..k re-analysed with
    the stage's recorded settings (the alpha spent at that look, as the stage spent it), and per wave the
    cumulative env steps (``steps``: each wave's own), the located interval and its width model-free
    ((p_different, p*], the pairwise walk) and model-based ((the largest p a metric's fit shows different,
    p_model], analysis.dose), and the criteria decided (equivalent or different) at p = 0.75 out of those
    judged there, pairwise and by the model. ``waves``: the archive manifest's waves ({"trials": [{"p",
    "seeds"}]})."""
    import warnings as _warnings

    from analysis import analyse
    from analysis.dose import at_dose, env_dose
    from analysis.loader import load_runs, source_settings
    from analysis.margins import env_facts
    from analysis.report import SPENDING
    from trainables.ppo.metrics import STABILITY_METRICS

    decided = (Verdict.EQUIVALENT, Verdict.DIFFERENT)
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore")  # the report lists what the analysis warns about
        loaded = load_runs(source)
        settings = source_settings(source)
    cells: set[tuple[float, int]] = set()
    out: list[dict[str, Any]] = []
    spent = 0.0
    for k, wave in enumerate(waves):
        cells |= {(float(t["p"]), int(s)) for t in wave.get("trials") or [] for s in t["seeds"]}
        spent += steps[k] if k < len(steps) else 0.0
        runs = {key: run for key, run in loaded.runs.items() if (key.p, key.seed) in cells}
        entry: dict[str, Any] = {"wave": k + 1, "env_steps": spent}
        try:
            with _warnings.catch_warnings():
                _warnings.simplefilter("ignore")
                envs = sorted({key.env_id for key in runs})
                analysis = analyse(runs, {e: env_facts(e) for e in envs}, settings.margins, settings.alpha,
                                   settings.looks, kl_estimate=settings.kl_estimate, max_seeds=settings.max_seeds,
                                   spending=SPENDING)
                env = next(iter(analysis.envs.values()))
                dose = env_dose(env.env_id, env.criterion_values, analysis.alpha_per_look, STABILITY_METRICS)
        except ValueError as exc:  # no p = 1 runs yet, or nothing to analyse
            out.append({**entry, "note": str(exc)})
            continue
        model_low = max((md.p_different for md in dose.per_metric.values() if md.p_different is not None),
                        default=None)
        pairwise = [c.verdict for m in STABILITY_METRICS for c in
                    (env.verdicts[(COST_P, m)].criteria if (COST_P, m) in env.verdicts else ())]
        model = [at_dose(r, round(1.0 - COST_P, 6)) for md in dose.per_metric.values() for r in md.criteria
                 if r.decidable] if COST_P in env.n_seeds else []
        entry.update({
            "seeds": {f"{p:g}": n for p, n in sorted(env.n_seeds.items(), reverse=True)},
            "model_free": _located(env.p_different, env.p_star),
            "model_based": _located(None if model_low is None else float(model_low),
                                    None if dose.p_model is None else float(dose.p_model)),
            f"decided_at_{COST_P:g}": {"pairwise": [sum(v in decided for v in pairwise), len(pairwise)],
                                       "model": [sum(v in decided for v in model), len(model)]},
        })
        out.append(entry)
    return out


def _hms(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def _share(x: float | None) -> str:
    return "-" if x is None else f"{x:.0%}"


def _steps(n: float) -> str:
    return f"{n / 1e6:.1f}M" if n >= 1e6 else f"{n / 1e3:.0f}k"


def record_markdown(record: Mapping[str, Any]) -> str:
    lines = [f"# Record: {record['experiment']} ({record['env_id']})", "",
             f"- study file: `{record['study_file']}`; complete: {'yes' if record['complete'] else 'no'}",
             f"- wall time: {_hms(record['wall_time_s'])} over {len(record['sessions'])} session(s); "
             f"env steps {_steps(record['env_steps'])}; core idle {_share(record['core_idle_share'])} of the "
             "machine's core-seconds (Ray start-up, stage ends, the analysis between waves, the report)",
             f"- machine: {record['machine']['cpu']}, {record['machine']['cores']} cores, "
             f"{record['machine']['memory_gib']} GiB, Python {record['machine']['python']}"]
    if record.get("load_average"):
        la = record["load_average"]
        lines.append(f"- load average while it ran: mean {la['mean']:g}, max {la['max']:g} ({la['samples']} samples)")
    lines.append(f"- archive: {record['archive']['bytes'] / 2**20:.1f} MiB, {record['archive']['runs']} runs, "
                 f"{record['archive']['metric_points']} metric points")
    lines += ["", "## Sessions", "", "| start | end | wall | exit | git | command |", "|---|---|---|---|---|---|"]
    for s in record["sessions"]:
        lines.append(f"| {s['start']} | {s['end']} | {_hms(s['wall_time_s'])} | "
                     f"{'running or killed' if s['exit'] is None else s['exit']} | {s.get('git', '-')[:10]} | "
                     f"`{s['command']}` |")
    lines += ["", "## Stages and waves", "",
              "Core idle: the share of the machine's core-seconds in that span that no trial used (a trial holds "
              "one core for its seeds).", "",
              "| stage | wave | status | p | seeds | seed runs (finished) | wall | core idle | env steps |",
              "|---|---|---|---|---|---|---|---|---|"]
    for st in record["stages"]:
        lines.append(f"| {st['stage']} | all | {st['status']} | | | {st['seed_runs']} ({st['finished_seed_runs']}) "
                     f"| {_hms(st['wall_time_s'])} | {_share(st['core_idle_share'])} | {_steps(st['env_steps'])} |")
        for w in st.get("waves", []):
            lines.append(f"| | {w['wave']} | {w['status']} | {', '.join(f'{p:g}' for p in w['p'])} | "
                         f"{'-'.join(map(str, w['seeds']))} | {w['seed_runs']} ({w['finished_seed_runs']}) | "
                         f"{_hms(w['wall_time_s'])} | {_share(w['core_idle_share'])} | {_steps(w['env_steps'])} |")
    dry = record.get("dry_run")
    if dry:
        tune = next((s for s in record["stages"] if s["stage"] == "tune"), None)
        th = next((s for s in record["stages"] if s["stage"] == "threshold"), None)
        first = th["waves"][0] if th and th.get("waves") else None
        lines += ["", "## The dry run's estimate against the real times", "",
                  "| | estimate | real | real / estimate |", "|---|---|---|---|"]
        for name, est, real in (("tune stage", dry.get("tune_s"), tune and tune["wall_time_s"]),
                                ("first threshold wave", dry.get("first_wave_s"), first and first["wall_time_s"]),
                                ("first threshold wave, the rate model at the chosen settings",
                                 dry.get("first_wave_at_chosen_s"), first and first["wall_time_s"])):
            if est is None and "chosen" in name:
                continue
            ratio = f"{real / est:.2f}" if est and real else "-"
            lines.append(f"| {name} | {_hms(est)} | {_hms(real)} | {ratio} |")
        ext = record.get("extension")
        note: list[str] = []
        if ext:
            est = ext["estimate"]
            # Per env step: the extension may stop short of its plan (a budget refusal, a session's end).
            ratio = (f"{(ext['wall_time_s'] / ext['env_steps']) / (est['planned_s'] / est['planned_env_steps']):.2f}"
                     if est.get("planned_s") and est.get("planned_env_steps") and ext["wall_time_s"]
                     and ext["env_steps"] else "-")
            planned = _steps(est["planned_env_steps"]) if est.get("planned_env_steps") is not None else "-"
            waves_added = (f"waves {ext['waves'][0]}-{ext['waves'][-1]}" if len(ext["waves"]) > 1
                           else f"wave {ext['waves'][0]}" if ext["waves"] else "no wave yet")
            lines.append(f"| the extension ({waves_added}, {ext['sessions']} session(s); the ratio per env step) | "
                         f"{_hms(est.get('planned_s'))}, "
                         f"{planned} steps | {_hms(ext['wall_time_s'])}, {_steps(ext['env_steps'])} steps | {ratio} |")
            budget, spent, settle = (est.get(k) for k in ("budget_env_steps", "spent_env_steps",
                                                           "settleable_env_steps"))
            left = _steps(budget - spent) if budget is not None and spent is not None else "-"
            rate = est.get("rate_env_steps_per_s")
            note = ["", "The extension's estimate (run/dry_run_extend.txt): the smaller of what the budget left "
                    f"({left}) and what every settleable p would take ({_steps(settle) if settle is not None else '-'}), "
                    + (f"at the rate measured over the committed threshold stage ({rate:,.0f} env steps/s)."
                       if rate else "with no rate in it (no time).")]
        lines += ["", "```", *dry["text"], "```", *note]
    lines += ["", "## Seeds per p", "", ", ".join(f"p={p}: {n}" for p, n in record["seeds_per_p"].items()), ""]
    lines += cost_lines(record.get("answer_cost"))
    return "\n".join(lines)


def _span(located: Mapping[str, Any]) -> str:
    low, high = located["interval"]
    if high is None:
        return "not located"
    return f"({_fmt(low) if low is not None else '-'}, {_fmt(high)}], width {_fmt(located['width'])}"


def cost_lines(cost: Sequence[Mapping[str, Any]] | None) -> list[str]:
    """record.md's "What the env steps bought" table (study_record's ``answer_cost``)."""
    if not cost:
        return []
    key = f"decided_at_{COST_P:g}"
    lines = ["## What the env steps bought", "",
             "The threshold stage's runs up to each wave re-analysed as the stage analysed them at that look: the "
             "located threshold (an interval's lower end '-' when no p is shown different: its width then counts "
             f"from 0) and the criteria decided (equivalent or different) at p = {COST_P:g} of those judged there.",
             "", f"| wave | env steps (cumulative) | model-free (p_different, p*] | model-based (different, p_model] "
             f"| decided at {COST_P:g}: pairwise | by the model |", "|---|---|---|---|---|---|"]
    for w in cost:
        if "note" in w:
            lines.append(f"| {w['wave']} | {_steps(w['env_steps'])} | {w['note']} | | | |")
            continue
        pair, model = w[key]["pairwise"], w[key]["model"]
        lines.append(f"| {w['wave']} | {_steps(w['env_steps'])} | {_span(w['model_free'])} | "
                     f"{_span(w['model_based'])} | {pair[0]} of {pair[1]} | {model[0]} of {model[1]} |")
    return lines + [""]


def collect(env: str, work: Path, results: Path) -> Path:
    """results/ENV from WORK/ENV (module docstring); returns the folder."""
    from analysis.report import main as report_main
    from records.archive import main as archive_main

    if env not in ENVS:
        raise ResultsError(f"unknown study {env!r}; one of {', '.join(ENVS)}")
    source = work / env
    db = source / "mlflow.db"
    if not db.is_file():
        raise ResultsError(f"{db} does not exist: run results/reproduce.sh {env} first (WORK={work})")
    out = results / env
    out.mkdir(parents=True, exist_ok=True)
    fresh = out / "archive.new"
    shutil.rmtree(fresh, ignore_errors=True)
    if archive_main(["export", "--experiment", env, "--out", str(fresh), "--tracking-uri", f"sqlite:///{db}"]) != 0:
        raise ResultsError(f"the export of {env} failed (above)")
    shutil.rmtree(out / "archive", ignore_errors=True)
    fresh.rename(out / "archive")
    for old in (*out.glob("*.png"), out / "report.md", out / "summary.json", out / "best_config.json"):
        old.unlink(missing_ok=True)
    from records import names as N
    from records.archive import ArchiveRunSource

    manifest = json.loads((out / "archive" / "manifest.json").read_text())
    finished = [r for r in ArchiveRunSource(out / "archive").trial_runs(None)
                if r.status != "RUNNING" or N.TAG_TRIAL_STATUS in r.tags]
    summary: dict[str, Any] = {"envs": {}}
    if finished:  # else no threshold seed run has ended yet: the archive and the record only
        if report_main(["--archive", str(out / "archive"), "--out", str(out)]) != 0:
            raise ResultsError(f"the report of {env} from its archive failed (above)")
        summary = json.loads((out / "summary.json").read_text())
    for path in manifest["study"].get("best_config", []):
        shutil.copyfile(out / "archive" / "files" / path, out / "best_config.json")
    # The run's own text files, so that a later session on a fresh WORK keeps its history (reproduce.sh
    # copies them back before it resumes the study from the archive). Copied first, and the record read
    # from the copies: the log of a study that is still running grows while the record is built, and the
    # committed record must be the one its committed log gives (tests/test_results.py rebuilds it).
    run = out / "run"
    run.mkdir(exist_ok=True)
    for name in RUN_FILES:
        if (source / name).is_file():
            shutil.copyfile(source / name, run / name)
    record = study_record(out / "archive", summary, *(run / n if (source / n).is_file() else source / n
                                                      for n in RUN_FILES))
    (out / "record.json").write_text(json.dumps(record, indent=2) + "\n")
    (out / "record.md").write_text(record_markdown(record))
    return out


def rebuild_record(env: str, results: Path) -> Path:
    """record.json and record.md of results/ENV again from what the folder holds (archive, summary.json,
    run/), the machine kept from the old record: after a change of what a record says, without the
    study's MLflow store."""
    if env not in ENVS:
        raise ResultsError(f"unknown study {env!r}; one of {', '.join(ENVS)}")
    out = results / env
    if not (out / "archive" / "manifest.json").is_file():
        raise ResultsError(f"{out / 'archive'} holds no archive: collect {env} first")
    summary = (json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file()
               else {"envs": {}})
    run = out / "run"
    record = study_record(out / "archive", summary, *(run / n if (run / n).is_file() else None
                                                      for n in RUN_FILES))
    if (out / "record.json").is_file():
        record["machine"] = json.loads((out / "record.json").read_text()).get("machine", record["machine"])
    (out / "record.json").write_text(json.dumps(record, indent=2) + "\n")
    (out / "record.md").write_text(record_markdown(record))
    return out


# -- the dry run's correction ----------------------------------------------------------------------------

def estimate_ratios(results: Path) -> dict[str, list[tuple[str, float]]]:
    """Real wall time over the dry run's estimate, per stage ("tune", "first_wave"), of every committed
    study whose record has both: [(study, ratio), ...]."""
    out: dict[str, list[tuple[str, float]]] = {"tune": [], "first_wave": []}
    for path in sorted(results.glob("*/record.json")):
        record = json.loads(path.read_text())
        dry = record.get("dry_run") or {}
        stages = {s["stage"]: s for s in record.get("stages", [])}
        tune = stages.get("tune") or {}
        waves = (stages.get("threshold") or {}).get("waves") or []
        real = {"tune": tune.get("wall_time_s") if tune.get("status") == "finished" else None,
                "first_wave": waves[0]["wall_time_s"] if waves and waves[0]["status"] == "finished" else None}
        # The tune estimate counts only from a dry run that modelled each configuration's rate; the first
        # wave's at the settings the tune stage chose where the dry run printed its rate model.
        estimate = {"tune": dry.get("tune_s") if "model" in dry else None,
                    "first_wave": dry.get("first_wave_at_chosen_s") or dry.get("first_wave_s")}
        for stage in ("tune", "first_wave"):
            if estimate[stage] and real[stage]:
                out[stage].append((record["experiment"], real[stage] / estimate[stage]))
    return out


# -- table ----------------------------------------------------------------------------------------------

def _fmt(x: float | None, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if abs(x) >= 10 ** digits:  # a return in the thousands as a whole number, not 3.6e+03
        return f"{x:.0f}"
    return f"{x:.{digits}g}"


def _stat(stat: Mapping[str, Any] | None, digits: int = 2) -> str:
    if not stat or stat.get("mean") is None:
        return "-"
    low, high = stat["ci"]
    return f"{_fmt(stat['mean'], digits)} [{_fmt(low, digits)}, {_fmt(high, digits)}]"


def _interval(env: Mapping[str, Any]) -> str:
    low = env["p_different"]
    return f"({_fmt(low)}, {_fmt(env['p_star'])}]" if low is not None else f"(-, {_fmt(env['p_star'])}]"


def _model(env: Mapping[str, Any]) -> str:
    """The dose-response p_model, on all criteria / on the settleable ones ('-' without a dose block)."""
    dose = env.get("dose")
    if not dose:
        return "-"
    return f"{_fmt(dose['p_model'])} / {_fmt(dose['p_model_settleable'])}"


def _at(env: Mapping[str, Any], p: str) -> str:
    verdicts = env["verdicts"].get(p)
    if not verdicts:
        return "not run"
    mark = {"equivalent": "=", "different": "≠", "inconclusive": "?", "insufficient": "…", "not decidable": "n/d"}
    return " ".join(f"{SHORT[m]}{mark.get(verdicts[m]['verdict'], '?')}" for m in METRICS if m in verdicts)


def _at_model(env: Mapping[str, Any], p: str) -> str:
    """Each metric's model-based verdict at p (the dose-response block's, its decidable criteria combined
    as the pairwise rule combines them); '-' without a dose block or a tested p."""
    from analysis.model import combine

    dose, d = env.get("dose"), round(1.0 - float(p), 12)
    if not dose:
        return "-"
    mark = {"equivalent": "=", "different": "≠", "inconclusive": "?", "insufficient": "…", "not decidable": "n/d"}
    out = []
    for m in METRICS:
        md = dose["per_metric"].get(m)
        if md is None:
            continue
        found = [Verdict(v) for c in md["criteria"].values() if not c.get("not_decidable")
                 for dose_d, v in zip(c["doses"], c["verdicts"]) if math.isclose(dose_d, d, abs_tol=1e-9)]
        out.append(f"{SHORT[m]}{mark.get(combine(found).value, '?') if found else 'n/d'}")
    return " ".join(out) or "-"


def _open(env: Mapping[str, Any]) -> str:
    parts = []
    for p in env["open_p"]:
        needed = [v.get("seeds_needed_design") or v.get("seeds_needed")
                  for v in env["verdicts"].get(f"{p:g}", {}).values() if v["verdict"] in ("inconclusive", "insufficient")]
        needed = [n for n in needed if n]
        parts.append(f"{p:g}" + (f" (up to {max(needed)} seeds per side)" if needed else ""))
    return ", ".join(parts) or "none"


def _arm(mech: Mapping[str, Any], p: str) -> str:
    row = mech.get("arms", {}).get(p)
    if not row:
        return "-"
    return " / ".join(_stat(row.get(a), 3) for a in ("subsample", "steps_matched", "resampled"))


def _would_take(path: Path) -> str:
    """What a study not yet run would take, from its committed dry run: '; dry run: about X with the first
    wave (corrected by the committed studies), Y at most' (empty without one)."""
    dry = read_dry_run(path)
    if dry is None:
        return ""
    text = "\n".join(dry["text"])
    whole = re.search(r"whole study: about (.+?) with the first wave, (.+?) at most", text)
    corrected = re.search(r"the whole study with its first wave about (.+)$", text, re.M)
    if whole is None:
        return ""
    first = f"{corrected.group(1).strip()} (corrected)" if corrected else whole.group(1)
    return f"; dry run: about {first} with the first wave, {whole.group(2)} at most"


def tables(results: Path) -> tuple[str, str]:
    """(results/README.md's generated block, README.md's short block)."""
    rows, mech_rows, arm_rows, short, paragraphs = [], [], [], [], []
    level = 0.95
    for name, env_id in ENVS.items():
        folder = results / name
        if not (folder / "summary.json").is_file():
            state = "not run yet" + _would_take(folder / "run" / "dry_run.txt")
            if (folder / "record.json").is_file():
                record = json.loads((folder / "record.json").read_text())
                state = "running: " + ", ".join(f"{s['stage']} {s['status']} ({s['finished_seed_runs']} seed runs)"
                                                for s in record["stages"])
                state += f"; {_hms(record['wall_time_s'])} so far"
            rows.append(f"| {env_id} | {state} | | | | | | | | |")
            short.append(f"| {env_id} | {state} | | | | | |")
            continue
        summary = json.loads((folder / "summary.json").read_text())
        record = json.loads((folder / "record.json").read_text())
        env = summary["envs"][env_id]
        level = summary.get("ci_level", level)
        done = "" if record["complete"] else " (study unfinished)"
        per = ", ".join(f"{SHORT[m]} {_fmt(env['per_metric'][m]['p_star'])}" for m in METRICS if m in env["per_metric"])
        seeds = ", ".join(f"{p}: {n}" for p, n in env["seeds"].items())
        cost = f"{_hms(record['wall_time_s'])}, {_steps(record['env_steps'])} steps"
        rows.append(f"| [{env_id}]({name}/report.md) | {_fmt(env['p_star'])}{done} | {_interval(env)} | {_model(env)} | "
                    f"{per} | {_at(env, PAPER_P)} | {_at_model(env, PAPER_P)} | {seeds} | {_open(env)} | {cost} |")
        short.append(f"| {env_id} | {_fmt(env['p_star'])}{done} | {_interval(env)} | {_model(env)} | "
                     f"{_at(env, PAPER_P)} | {_at_model(env, PAPER_P)} | {cost} |")
        mech = env.get("mechanism", {})
        at = mech.get("at_p1", {})
        mech_rows.append(f"| {env_id} | {_fmt(env['p_star'])} | " + " | ".join(_stat(at.get(k)) for k in (
            "grad_cosine_lag1", "grad_cosine_lag4", "grad_cosine_lag64", "grad_cosine_random_pairs",
            "grad_design_effect", "b_simple_over_T")) + " |")
        arm_rows.append(f"| {env_id} | {_arm(mech, '0.75')} | {_arm(mech, '0.5')} |")
        paragraphs.append(paragraph(env_id, env, record))
    legend = ("Verdicts at p = 0.75, pairwise (that p's seeds against p = 1's alone) and model-based (the "
              "dose-response bound at d = 0.25 from every p's seeds, each metric's decidable criteria combined as "
              "the pairwise rule combines them): = equivalent, ≠ different (adjusted), ? inconclusive, … "
              "insufficient, n/d not decidable; kl (kl_after), ent entropy, ev explained_variance, vb value_bias, cl critic_loss, ret "
              "eval_return. Intervals are (largest p shown different, p*]. Model-based: the dose-response p_model "
              "(docs/analysis.md), on all criteria / on those settleable with the plan's seeds. Open p: the p whose verdict more seeds can "
              "change so that p* moves, with the baseline p = 1 that every comparison shares, and the most seeds "
              "per side that a criterion there needs (design figure); the shipped studies stop at 20 seeds per p.")
    block = "\n".join([
        "| env | p* (all metrics) | interval | model-based | each metric's own p* | at p = 0.75, pairwise "
        "| at p = 0.75, model-based | seeds per p | open p | cost |",
        "|---|---|---|---|---|---|---|---|---|---|", *rows, "", legend, "",
        f"The mechanism at p = 1 (tail window, seed mean [{level * 100:.3g}% t interval]; not judged):", "",
        "| env | p* | cos lag 1 | cos lag 4 | cos lag 64 | cos random pairs | design effect | B_simple / T |",
        "|---|---|---|---|---|---|---|---|", *mech_rows, "",
        f"Final return of subsample / steps_matched / resampled (seed mean [{level * 100:.3g}% t interval]):", "",
        "| env | p = 0.75 | p = 0.5 |", "|---|---|---|", *arm_rows, "", "\n\n".join(paragraphs)])
    short_block = "\n".join(["| env | p* | interval | model-based | at p = 0.75, pairwise | at p = 0.75, model-based "
                              "| cost |", "|---|---|---|---|---|---|---|",
                             *short, "",
                             "p* and its interval: the pairwise walk (no shape assumed); model-based: the dose-response "
                             "model's p_model across p, on all criteria / on those the plan's seeds can settle. Verdicts "
                             "at p = 0.75 per metric (= equivalent, ≠ different, ? inconclusive), pairwise (0.75's "
                             "seeds against p = 1's) and model-based (the dose-response bound there, from every p's "
                             "seeds); the whole table, each "
                             "metric's own p*, the mechanism and the control arms: [results/README.md](results/README.md)."])
    return block, short_block


def _said(env: Mapping[str, Any], p: str) -> str:
    """'At p = X, equivalent: kl, ...; inconclusive: ...' in the verdicts' words (or that p has not run)."""
    at = env["verdicts"].get(p, {})
    groups: dict[str, list[str]] = {}
    for m in METRICS:
        if m in at:
            groups.setdefault(at[m]["verdict"], []).append(m)
    if not groups:
        return f"No seed run at p = {p} has finished yet"
    order = [v for v in SAID_ORDER if v in groups] + sorted(set(groups) - set(SAID_ORDER))
    return f"At p = {p}, " + "; ".join(f"{v}: {', '.join(groups[v])}" for v in order)


def paragraph(env_id: str, env: Mapping[str, Any], record: Mapping[str, Any]) -> str:
    """What the paper claimed and what the study found for one environment, in the verdicts' words only."""
    tried = PAPER_TRIED.get(env_id, (PAPER_P,))
    ran = tried[0] if len(tried) == 1 else ", ".join(tried[:-1]) + " and " + tried[-1]
    claim = ("The paper: p = 0.75 is the lowest p at which every stability metric agrees with vanilla PPO; on "
             f"{env_id} it ran p = {ran} (curves only, 5 seeds"
             + (", fewer epochs and a narrower network at lower p" if env_id in PAPER_LOWERED_SETTINGS else "")
             + ").")
    said = ". ".join(_said(env, p) for p in sorted(set((PAPER_P, *tried)), key=float, reverse=True))
    p_star = env["p_star"]
    found = (f"p* = {p_star:g}, in {_interval(env)}" if p_star < 1 else
             "no p < 1 is shown equivalent on every metric (p* = 1)")
    unfinished = "" if record["complete"] else " The study is unfinished; these verdicts are of the seeds run so far."
    at1 = env.get("mechanism", {}).get("at_p1", {})
    mech = ""
    if "grad_cosine_lag1" in at1 and "grad_cosine_random_pairs" in at1:
        mech = (f" At p = 1 the gradients of neighbouring transitions have a mean cosine of "
                f"{_stat(at1['grad_cosine_lag1'])} against {_stat(at1['grad_cosine_random_pairs'])} for random "
                f"pairs" + (f", and the design effect is {_stat(at1['grad_design_effect'])}"
                            if "grad_design_effect" in at1 else "") + ".")
    arms = env.get("mechanism", {}).get("arms", {}).get(PAPER_P, {})
    if "steps_matched" in arms and "resampled" in arms:
        mech += (f" Final return at p = 0.75: subsample {_stat(arms.get('subsample'), 3)}, steps_matched "
                 f"{_stat(arms['steps_matched'], 3)}, resampled {_stat(arms['resampled'], 3)}.")
    return (f"**{env_id}.** {claim} The study (every p at the p = 1 settings): {found}. {said}. "
            f"Open p: {_open(env)}.{mech}{unfinished}")


def _replace(text: str, block: str) -> str:
    if BEGIN not in text or END not in text:
        raise ResultsError(f"no {BEGIN} ... {END} markers")
    head, rest = text.split(BEGIN, 1)
    return head + BEGIN + "\n" + block + "\n" + END + rest.split(END, 1)[1]


def write_tables(results: Path, readme: Path) -> None:
    block, short = tables(results)
    target = results / "README.md"
    target.write_text(_replace(target.read_text(), block))
    readme.write_text(_replace(readme.read_text(), short))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m study.results", description=__doc__.split("\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    c = commands.add_parser("collect", help="archive, report and record one study into results/ENV")
    c.add_argument("env", help=f"one of {', '.join(ENVS)}")
    c.add_argument("--work", type=Path, default=Path(os.environ.get("WORK", "results-work")),
                   help="where results/reproduce.sh ran the studies (default $WORK, else results-work)")
    c.add_argument("--results", type=Path, default=Path("results"))
    r = commands.add_parser("record", help="rebuild results/ENV/record.json and record.md from that folder alone")
    r.add_argument("env", help=f"one of {', '.join(ENVS)}")
    r.add_argument("--results", type=Path, default=Path("results"))
    t = commands.add_parser("table", help="write the results tables into results/README.md and README.md")
    t.add_argument("--results", type=Path, default=Path("results"))
    t.add_argument("--readme", type=Path, default=Path("README.md"))
    args = parser.parse_args(argv)
    try:
        if args.command == "collect":
            out = collect(args.env, args.work, args.results)
            print(f"collected {args.env} into {out}")
        elif args.command == "record":
            out = rebuild_record(args.env, args.results)
            print(f"rebuilt {out / 'record.json'} and {out / 'record.md'}")
        else:
            write_tables(args.results, args.readme)
            print(f"wrote the tables into {args.results / 'README.md'} and {args.readme}")
    except ResultsError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
