"""The committed answer is the data's: every results/<env>/summary.json is what `study.report --archive`
makes of the archive beside it, its record agrees with that archive, and the two results tables are what
`python -m study.results table` writes from the committed files. Reading an archive's tables directly
takes seconds per study, so this runs in `make test`."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from analysis.report import main as report_main
from study import results as R
from records.archive import ArchiveRunSource

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
COLLECTED = sorted(p.parent.parent.name for p in RESULTS.glob("*/archive/manifest.json"))


def test_every_collected_study_is_a_default_study_with_all_its_files() -> None:
    assert COLLECTED, "no study collected under results/"
    for name in COLLECTED:
        folder = RESULTS / name
        assert name in R.ENVS
        env_id = R.ENVS[name]
        record = json.loads((folder / "record.json").read_text())
        assert (folder / "record.md").is_file()
        if not (folder / "summary.json").is_file():  # collected before any threshold seed run ended
            assert not record["complete"] and all(
                s["stage"] == "tune" or s["finished_seed_runs"] == 0 for s in record["stages"])
            continue
        for file in ("report.md", "best_config.json", f"{env_id}_curves.png", f"{env_id}_verdicts.png",
                     f"{env_id}_dose.png"):
            assert (folder / file).is_file(), folder / file
        assert not list(folder.rglob("*.pkl")) and not list(folder.rglob("checkpoint*"))  # no checkpoints


def assert_same_summary(rebuilt, committed, path: str = "", rel: float = 1e-9) -> None:
    """Equal, except that floats need agree only to ``rel``: the fits' last digits depend on the CPU
    (OpenBLAS picks its kernels per CPU; an AMD EPYC with AVX-512 rebuilt the summaries committed on another
    machine with relative differences up to 3.3e-13 and identical reports). Keys, lengths, strings, ints,
    None and every verdict must be the same."""
    if isinstance(committed, dict):
        assert isinstance(rebuilt, dict) and rebuilt.keys() == committed.keys(), path
        for key in committed:
            assert_same_summary(rebuilt[key], committed[key], f"{path}/{key}", rel)
    elif isinstance(committed, list):
        assert isinstance(rebuilt, list) and len(rebuilt) == len(committed), path
        for i, (a, b) in enumerate(zip(rebuilt, committed)):
            assert_same_summary(a, b, f"{path}/{i}", rel)
    elif isinstance(committed, float) and isinstance(rebuilt, float):
        assert math.isclose(rebuilt, committed, rel_tol=rel, abs_tol=1e-300) or (
            math.isnan(rebuilt) and math.isnan(committed)), (path, rebuilt, committed)
    else:
        assert type(rebuilt) is type(committed) and rebuilt == committed, (path, rebuilt, committed)


def test_the_summary_comparison_allows_only_the_last_digits() -> None:
    committed = {"a": [1.0, 0.1 + 0.2, None, "equivalent"], "n": 3, "nan": float("nan")}
    assert_same_summary({"a": [1.0, 0.3 * (1 + 1e-13), None, "equivalent"], "n": 3, "nan": float("nan")},
                        committed)
    for wrong in ({"a": [1.0, 0.3 * (1 + 1e-6), None, "equivalent"], "n": 3, "nan": float("nan")},
                  {"a": [1.0, 0.3, None, "inconclusive"], "n": 3, "nan": float("nan")},
                  {"a": [1.0, 0.3, None, "equivalent"], "n": 3.0, "nan": float("nan")},
                  {"a": [1.0, 0.3, None], "n": 3, "nan": float("nan")},
                  {"a": [1.0, 0.3, None, "equivalent"], "n": 3, "nan": 1.0},
                  {"a": [1.0, 0.3, None, "equivalent"], "n": 3}):
        with pytest.raises(AssertionError):
            assert_same_summary(wrong, committed)


@pytest.mark.parametrize("name", [n for n in COLLECTED if (RESULTS / n / "summary.json").is_file()])
def test_the_committed_summary_is_rebuilt_from_its_archive(name: str, tmp_path: Path) -> None:
    folder = RESULTS / name
    assert report_main(["--archive", str(folder / "archive"), "--out", str(tmp_path)]) == 0
    rebuilt = json.loads((tmp_path / "summary.json").read_text())
    committed = json.loads((folder / "summary.json").read_text())
    assert_same_summary(rebuilt, committed)
    assert (tmp_path / "report.md").read_text() == (folder / "report.md").read_text()
    record = json.loads((folder / "record.json").read_text())
    env = committed["envs"][R.ENVS[name]]
    assert record["env_id"] == R.ENVS[name] and record["seeds_per_p"] == env["seeds"]
    manifest = json.loads((folder / "archive" / "manifest.json").read_text())
    assert record["archive"]["metric_points"] == manifest["tables"]["metrics"]["rows"]
    threshold = next(s for s in record["stages"] if s["stage"] == "threshold")
    # Every seed run of the threshold stage belongs to exactly one wave.
    assert sum(w["seed_runs"] for w in threshold["waves"]) == threshold["seed_runs"]


def test_the_tables_are_those_the_committed_files_give() -> None:
    block, short = R.tables(RESULTS)
    for path, expected in ((RESULTS / "README.md", block), (ROOT / "README.md", short)):
        text = path.read_text()
        assert text.split(R.BEGIN, 1)[1].split(R.END, 1)[0].strip() == expected.strip(), path
    lines = block.splitlines()  # one markdown paragraph per environment: a blank line before each
    starts = [i for i, ln in enumerate(lines) if ln.startswith("**")]
    answered = [name for name in COLLECTED if (RESULTS / name / "summary.json").is_file()]
    assert len(starts) == len(answered) and all(lines[i - 1] == "" for i in starts)


def record(name: str, tune: float, first_wave: float, status: str = "finished", model: bool = True) -> dict:
    dry = {"tune_s": 100.0, "first_wave_s": 200.0} | ({"model": [1e-5, 1e-10]} if model else {})
    return {"experiment": name, "dry_run": dry,
            "stages": [{"stage": "tune", "status": status, "wall_time_s": tune},
                       {"stage": "threshold", "status": status,
                        "waves": [{"wave": 1, "status": status, "wall_time_s": first_wave}]}]}


def test_the_dry_run_is_corrected_by_the_committed_real_over_estimate_ratios(tmp_path: Path, capsys) -> None:
    from study.run import RateModel, StagePlan, print_correction

    for name, rec in (("a", record("a", 150.0, 300.0)), ("b", record("b", 250.0, 500.0)),
                      ("c", record("c", 900.0, 900.0, status="running")),  # an unfinished stage does not count
                      ("d", record("d", 1000.0, 400.0, model=False))):  # an unmodelled tune estimate neither
        (tmp_path / name).mkdir()
        (tmp_path / name / "record.json").write_text(json.dumps(rec))
    ratios = R.estimate_ratios(tmp_path)
    assert ratios == {"tune": [("a", 1.5), ("b", 2.5)], "first_wave": [("a", 1.5), ("b", 2.5), ("d", 2.0)]}
    plans = [StagePlan("tune", 4, 20, 1000, 20_000, []), StagePlan("threshold", 8, 40, 1000, 160_000, [])]
    flat = RateModel({}, 1 / 100, 0.0)  # 100 env steps/s whatever the settings
    print_correction(plans, flat, slots=2, results=tmp_path)
    # Median factor 2 on 20k and on the first wave's 40k env steps, at 100 steps/s on 2 slots: 600 s.
    out = capsys.readouterr().out
    assert "tune a 1.50, b 2.50" in out and "about 10 min" in out
    # The study's own ratio where it has one: b's 2.5 on both stages, 750 s.
    print_correction(plans, flat, slots=2, results=tmp_path, name="b")
    assert "about 12 min" in capsys.readouterr().out
    print_correction(plans, flat, slots=2, results=tmp_path / "none")
    assert capsys.readouterr().out == ""


def test_the_rate_model_prices_width_and_epochs() -> None:
    from study.run import RateModel

    model = RateModel({"d_model": 128, "update_epochs": 1}, a=1e-5, b=1e-10)
    assert model.seconds_per_step() == pytest.approx(1e-5 + 1e-10 * 2 * 128**2)
    assert model.seconds_per_step({"d_model": 256, "update_epochs": 4}) == pytest.approx(1e-5 + 1e-10 * 5 * 256**2)


def test_a_study_over_two_sessions_is_recorded_with_both_and_its_dry_run(tmp_path: Path) -> None:
    log = tmp_path / "log.txt"
    log.write_text("\n".join([
        "2026-12-20T10:00:00Z command: python -m study.run search_spaces/hopper.py --tracking-uri sqlite:///x",
        "2026-12-20T10:00:00Z git: abc123",
        "2026-12-20T10:30:00Z [tune] trials 3 done",  # then the machine went away: no exit line
        "2026-12-21T09:00:00Z command: python -m study.run search_spaces/hopper.py --resume",
        "2026-12-21T09:00:00Z git: def456",
        "2026-12-21T10:00:00Z exit: 0", ""]))
    sessions = R.read_log(log)["sessions"]
    assert [(s["git"], s["exit"], s["wall_time_s"]) for s in sessions] == [("abc123", None, 1800.0),
                                                                           ("def456", 0, 3600.0)]
    load = tmp_path / "load.log"
    load.write_text("2026-12-20T10:01:00Z load 2.10 1.50 1.00\n2026-12-20T10:02:00Z load 3.90 2.00 1.20\n")
    assert R.read_load(load) == {"mean": 3.0, "max": 3.9, "samples": 2}
    dry = tmp_path / "dry_run.txt"
    dry.write_text("measured 2026-12-20T09:59:00Z, load 0.5 0.4 0.3\n"
                   "    stage tune: about 44 min at most (ASHA stops weak trials earlier)\n"
                   "  rough estimate: one trial of 5 seed(s) trains Hopper-v5 at 6,890 env steps/s here (...); "
                   "2 trial(s) at a time on 2 CPUs\n"
                   "    rate model: seconds per env step = 2.5e-05 + 2.1e-10 x (update_epochs + 1) x d_model^2\n"
                   "    stage threshold: about 1.5 h to 2 h for the first wave, 5.8 h at most (if every wave runs)\n")
    parsed = R.read_dry_run(dry)
    assert parsed["tune_s"] == 44 * 60 and parsed["first_wave_s"] == 1.5 * 3600
    assert parsed["model"] == [2.5e-05, 2.1e-10] and parsed["slots"] == 2
    assert R.read_log(tmp_path / "none.txt") == {"sessions": []} and R.read_load(tmp_path / "none") is None
    assert R.main(["collect", "pong", "--work", str(tmp_path)]) == 2
    assert R.main(["collect", "hopper", "--work", str(tmp_path)]) == 2  # no store there: says how to run it


def test_a_study_not_run_yet_says_what_its_dry_run_says_it_would_take(tmp_path: Path) -> None:
    (tmp_path / "hopper" / "run").mkdir(parents=True)
    (tmp_path / "hopper" / "run" / "dry_run.txt").write_text(
        "    whole study: about 2.1 h with the first wave, 9.7 h at most, plus Ray start-up\n"
        "    corrected by the real / estimate ratios of the committed studies (first wave cartpole 1.52; "
        "results/*/record.md): the whole study with its first wave about 3.4 h\n")
    block, short = R.tables(tmp_path)
    hopper = next(ln for ln in block.splitlines() if ln.startswith("| Hopper-v5"))
    assert "not run yet; dry run: about 3.4 h (corrected) with the first wave, 9.7 h at most" in hopper
    assert "| HalfCheetah-v5 | not run yet |" in block  # no dry run: nothing claimed
    assert "3.4 h (corrected)" in short


def test_each_paragraph_names_the_p_the_paper_ran_there_and_the_verdicts_at_each() -> None:
    summary = json.loads((RESULTS / "acrobot" / "summary.json").read_text())
    record = json.loads((RESULTS / "acrobot" / "record.json").read_text())
    env = summary["envs"]["Acrobot-v1"]
    text = R.paragraph("Acrobot-v1", env, record)
    assert "on Acrobot-v1 it ran p = 0.8 and 0.65" in text
    for p in ("0.8", "0.75", "0.65"):  # the paper's p values and 0.75, each with its six verdicts
        said = text.split(f"At p = {p}, ", 1)[1].split(". ", 1)[0]
        assert sorted(m for part in said.split("; ") for m in part.split(": ", 1)[1].split(", ")) == sorted(R.METRICS)
        groups = dict(part.split(": ", 1) for part in said.split("; "))
        assert "eval_return" in groups[env["verdicts"][p]["eval_return"]["verdict"]].split(", ")
        named = [part.split(": ", 1)[0] for part in said.split("; ")]  # equivalent first, whatever kl's is
        assert named == [v for v in R.SAID_ORDER if v in named]


@pytest.mark.parametrize("name", COLLECTED)
def test_the_committed_record_is_rebuilt_from_its_archive_and_logs(name: str) -> None:
    """record.json is the data's (the machine aside), and a stage's or wave's wall time counts only the
    sessions' time: a study continued two days later does not count the days between."""
    folder = RESULTS / name
    committed = json.loads((folder / "record.json").read_text())
    summary = (json.loads((folder / "summary.json").read_text()) if (folder / "summary.json").is_file()
               else {"envs": {}})
    run = folder / "run"
    rebuilt = R.study_record(folder / "archive", summary, *(run / n for n in R.RUN_FILES))
    assert {k: v for k, v in rebuilt.items() if k != "machine"} == {
        k: v for k, v in committed.items() if k != "machine"}
    total = committed["wall_time_s"]
    for stage in committed["stages"]:
        for part in (stage, *stage.get("waves", [])):
            assert part["wall_time_s"] is None or part["wall_time_s"] <= total + 1, (stage["stage"], part)


@pytest.mark.parametrize("name", [n for n in COLLECTED if (RESULTS / n / "run" / "dry_run.txt").is_file()])
def test_the_first_wave_is_priced_whole_while_it_runs(name: str) -> None:
    """The rate model's estimate of the first wave at the chosen settings is the wave the dry run planned
    (60 seed runs), not the part of it that had started when the study was collected."""
    from records import names as N

    folder = RESULTS / name
    dry = R.read_dry_run(folder / "run" / "dry_run.txt")
    source = ArchiveRunSource(folder / "archive")
    record = json.loads((folder / "record.json").read_text())
    assert dry["first_wave_seed_runs"] == 60 and dry["slots"] == 2
    running, finished = {"seed_runs": 10, "status": "running"}, {"seed_runs": 60, "status": "finished"}
    if "model" not in dry:
        # Acrobot and CartPole were measured before the dry run printed its rate model: no estimate at the
        # chosen settings, and the record compares the first wave with the dry run's own figure for the
        # whole wave (its "about N min for the first wave"), which no wave's progress changes.
        assert R.first_wave_at_chosen(dry, source, running) is None
        assert R.first_wave_at_chosen(dry, source, finished) is None
        assert record["dry_run"]["first_wave_s"] == dry["first_wave_s"]
        assert record["dry_run"]["first_wave_at_chosen_s"] is None
        wave = next(s for s in record["stages"] if s["stage"] == "threshold")["waves"][0]
        assert dict(R.estimate_ratios(RESULTS)["first_wave"])[name] == wave["wall_time_s"] / dry["first_wave_s"]
        # Their archives still price a running wave whole under a rate model: a stand-in one.
        dry = dry | {"model": [2e-5, 1e-10]}
    else:  # the record holds the whole wave's price
        assert record["dry_run"]["first_wave_at_chosen_s"] == R.first_wave_at_chosen(dry, source, finished)
    started = R.first_wave_at_chosen(dry, source, running)
    assert started is not None and started == R.first_wave_at_chosen(dry, source, finished)
    # Worked out here: 60 seed runs x the budget x the seconds per env step at the chosen width and epochs,
    # over the 2 trials that run at a time (12 trials of 5 seeds).
    stage = next(r for r in source.runs if r.tags.get(N.TAG_ROLE) == N.ROLE_STAGE
                 and r.tags.get(N.TAG_STAGE) == N.STAGE_THRESHOLD)
    chosen = next(r for r in source.runs if r.tags.get(N.TAG_ROLE) == N.ROLE_TRIAL
                  and r.tags.get(N.TAG_STAGE) == N.STAGE_THRESHOLD and float(r.params["subsample_fraction"]) == 1)
    a, b = dry["model"]
    per_step = a + b * (int(chosen.params["update_epochs"]) + 1) * int(chosen.params["d_model"]) ** 2
    assert started == pytest.approx(60 * float(stage.params["budget_steps"]) * per_step / 2, rel=1e-12)


def test_a_return_in_the_thousands_is_written_whole() -> None:
    """HalfCheetah-v5's returns read 3.6e+03 [1.9e+03, 5.3e+03] in the arms table."""
    assert R._stat({"mean": 3598.4, "ci": [1897.6, 5299.2]}, 3) == "3598 [1898, 5299]"
    assert R._stat({"mean": 0.05575, "ci": [-0.000033, 214.2]}, 2) == "0.056 [-3.3e-05, 214]"
    assert R._fmt(-81.94) == "-81.9" and R._fmt(None) == "-"


def test_an_extension_is_recorded_against_its_own_dry_run(tmp_path: Path) -> None:
    """The extension's estimate is the smaller of what the budget left and what every settleable p takes,
    at the measured rate; its real side is the waves that started in the extension's sessions."""
    record = json.loads((RESULTS / "cartpole" / "record.json").read_text())
    ext = record["extension"]
    waves = next(s for s in record["stages"] if s["stage"] == "threshold")["waves"]
    assert ext["waves"] == [5, 6, 7] and ext["sessions"] == 1
    assert ext["env_steps"] == sum(w["env_steps"] for w in waves[4:])
    assert ext["wall_time_s"] == record["sessions"][1]["wall_time_s"]
    est = ext["estimate"]
    assert est["budget_env_steps"] == 90e6 and est["spent_env_steps"] == 45.1e6
    assert est["planned_env_steps"] == pytest.approx(44.9e6) and est["settleable_env_steps"] == 165e6
    assert est["planned_s"] == pytest.approx(44.9e6 / 80249)
    row = next(ln for ln in (RESULTS / "cartpole" / "record.md").read_text().splitlines()
               if ln.startswith("| the extension (waves 5-7, 1 session(s); the ratio per env step) |"))
    per_step = (ext["wall_time_s"] / ext["env_steps"]) / (est["planned_s"] / est["planned_env_steps"])
    assert row.endswith(f"| {per_step:.2f} |"), row
    # A plan the budget does not bind is priced whole; a file without a rate gives no time.
    f = tmp_path / "dry_run_extend.txt"
    f.write_text("    budget: 400M env steps for the whole stage (the first wave 30M)\n"
                 "    every settleable p: 20 seed runs, 10.5M env steps, 0.1 h here; spent so far 45M\n")
    parsed = R.read_dry_run_extend(f)
    assert parsed["planned_env_steps"] == pytest.approx(10.5e6) and parsed["planned_s"] is None
    assert R.read_dry_run_extend(tmp_path / "absent.txt") is None
