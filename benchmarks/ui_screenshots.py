"""Screenshots of a finished study in the MLflow UI, and the check that ``study.ui``'s links open what they say.

    .venv/bin/python benchmarks/ui_screenshots.py --store mlflow.db                     # -> docs/images/
    .venv/bin/python benchmarks/ui_screenshots.py --store /path/mlflow.db --experiment cartpole-quick --out /tmp/shots

Needs, besides the project: playwright for Python and a Chromium. Neither is a project dependency:
``.venv/bin/python -m pip install playwright`` (or ``pip install --target DIR playwright`` and
``PYTHONPATH=DIR``), and the system Chromium (Debian: ``apt-get install chromium``); the script points
playwright at it (``--chromium``), so ``playwright install`` (a browser download) is not needed.

What it does, on a copy of the store in a temporary folder (the given store is never written). The store
needs the ``group`` tag and the judged values (a study writes them; after an archive import run
``python -m study.views`` on the store first):

1. writes the saved views of ``study.ui.saved_view_tags`` to the copy's experiment (to check
   ``saved_view_link``);
2. starts ``mlflow ui`` on the copy, bound to 127.0.0.1, one worker, and waits for ``/health``;
3. drives headless Chromium and checks, failing loudly when the UI does not show what is expected:
   - ``runs_link``: the runs table, the search box holding the compared arm's filter, its seed runs listed
     flat (no stage run, no control arm), a p = 1 run first -> ``runs_link.png``;
   - grouping by hand ("Group by" -> Tags -> ``group``): one group per p of the compared arm
     -> ``runs_grouped.png``;
   - back in the table, the grouping removed (its ``x``), the search ``tags.role = 'analysis'`` lists the
     analysis run alone;
   - ``saved_view_link`` of both views, in a fresh browser profile each, table and chart view: the
     groups of the view (the compared arm's p; the control arms with p = 1), the judged values as
     columns in their order and as charts, the UI's shared-view banner, and the first screen's time
     (``FirstScreen``) -> ``saved_view_table.png``, ``saved_view_charts.png``, ``controls_view_table.png``,
     ``controls_view_charts.png``;
   - in the compared arm's chart view, the charts' search set to ``study.ui.CHARTS_FILTER``: exactly the
     six judged curves (``kl_after``, not ``kl``), the kl_after chart's legend naming every group
     -> ``charts_grouped.png``, ``chart_kl_after.png``, ``chart_eval_return.png``;
   - ``run_link`` of the analysis run's ``report.md``: the rendered report -> ``analysis_report.png``;
   - a p = 1 seed run's page: clicking its ``repro.command`` tag shows the command the store holds
     -> ``repro_command.png``;
4. prints the first-screen times and stops the server and removes the copy.

Artifacts (the report) are read where the store's runs say they are. Exit code 0 when every check
passed, 1 when one failed (the message names it; a screenshot of the page is left as ``failed.png``),
2 for bad arguments. The server runs with one worker and without MLflow's job runner
(``MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false``): it then answers in under 10 s and holds about 0.5 GiB,
where a default ``mlflow ui`` holds about 3 GiB (4 workers, the job runner, 8 job consumers).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from mlflow.tracking import MlflowClient

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's study.ui, whatever the environment has installed

from records.names import (JUDGED_FINAL_RETURN, ROLE_ANALYSIS, STAGE_THRESHOLD, TAG_GROUP, TAG_METHOD,
                           TAG_REPRO_COMMAND, TAG_ROLE, TAG_STAGE, CONTROL_METHODS)
from study.ui import (CHARTS_FILTER, COMPARED_FILTER, COMPARED_METRICS, THRESHOLD_TRIALS_FILTER, judged_columns,
                      run_link, runs_link, saved_view_link, saved_view_tags)

VIEWPORT = {"width": 1400, "height": 900}
COLORS = 256
"""Default palette size of the written PNGs (``--colors``; 0 keeps full colour)."""
# The MLflow Assistant panel opens itself on a first visit and covers a third of the page.
CLOSE_ASSISTANT = ("try { localStorage.setItem('mlflow.assistant.panelOpen_v1', 'false');"
                   " localStorage.setItem('mlflow.assistant.fab.autoOpenedOnFirstLoad_v1', 'true'); } catch (e) {}")


class CheckFailed(Exception):
    """The UI did not show what a link or a documented step promises."""


@dataclass(frozen=True)
class StudyFacts:
    """What the store holds for the comparison, read with MLflow's client."""

    experiment_id: str
    """The study's experiment."""
    trial_names: tuple[str, ...]
    """Run names of the threshold stage's seed runs of the compared arm (vanilla and subsample)."""
    groups: tuple[str, ...]
    """Their group tags (``1 vanilla``, ``0.9 subsample``, ...), largest p first."""
    control_groups: tuple[str, ...]
    """The groups of the control arms' view: the control arms' groups and the baseline's, in the UI's order."""
    judged: tuple[str, ...]
    """The judged-value metric keys the seed runs hold (``study.views``)."""
    analysis_run_id: str | None
    """The threshold report's analysis run, if there is one."""
    baseline_run_id: str
    """One p = 1 seed run."""
    baseline_command: str
    """Its ``repro.command`` tag."""


def read_facts(tracking_uri: str, experiment: str | None) -> StudyFacts:
    """The experiment (by name, or the one with threshold seed runs) and what it holds."""
    client = MlflowClient(tracking_uri)
    if experiment is not None:
        found = client.get_experiment_by_name(experiment)
        if found is None:
            names = [e.name for e in client.search_experiments()]
            raise SystemExit(f"error: no experiment {experiment!r} in the store; it has {names}")
        candidates = [found]
    else:
        candidates = [e for e in client.search_experiments()
                      if client.search_runs([e.experiment_id], THRESHOLD_TRIALS_FILTER, max_results=1)]
        if len(candidates) != 1:
            raise SystemExit(f"error: {len(candidates)} experiments have threshold seed runs "
                             f"({[e.name for e in candidates]}); name one with --experiment")
    exp_id = candidates[0].experiment_id
    trials = client.search_runs([exp_id], THRESHOLD_TRIALS_FILTER, max_results=50_000)
    if not trials:
        raise SystemExit(f"error: experiment {candidates[0].name!r} has no threshold seed runs "
                         f"({THRESHOLD_TRIALS_FILTER})")
    missing = [r.info.run_name for r in trials if TAG_GROUP not in r.data.tags]
    if missing:
        raise SystemExit(f"error: {len(missing)} seed runs have no {TAG_GROUP!r} tag (e.g. {missing[0]!r}); run "
                         "python -m study.views on the store first")
    compared = [r for r in trials if r.data.tags.get(TAG_METHOD) not in CONTROL_METHODS]
    controls = [r for r in trials if r.data.tags.get(TAG_METHOD) != "subsample"]
    groups = tuple(sorted({r.data.tags[TAG_GROUP] for r in compared}, reverse=True))
    if not groups[0].startswith("1 "):
        raise SystemExit(f"error: the threshold stage has no p = 1 runs (groups {groups})")
    baseline = next(r for r in compared if r.data.tags[TAG_GROUP] == groups[0])
    analysis = client.search_runs([exp_id], f"tags.{TAG_ROLE} = '{ROLE_ANALYSIS}' and "
                                  f"tags.{TAG_STAGE} = '{STAGE_THRESHOLD}'", max_results=1)
    judged = tuple(k for k in judged_columns() if all(k in r.data.metrics for r in compared))
    if JUDGED_FINAL_RETURN not in judged:
        raise SystemExit("error: the seed runs hold no judged values; run python -m study.views on the store first")
    return StudyFacts(experiment_id=exp_id, trial_names=tuple(r.info.run_name for r in compared), groups=groups,
                      control_groups=tuple(sorted({r.data.tags[TAG_GROUP] for r in controls}, reverse=True)),
                      judged=judged, analysis_run_id=analysis[0].info.run_id if analysis else None,
                      baseline_run_id=baseline.info.run_id,
                      baseline_command=baseline.data.tags.get(TAG_REPRO_COMMAND, ""))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(db: Path, port: int, log: Path, timeout_s: float) -> subprocess.Popen[bytes]:
    """``mlflow ui`` on the sqlite file ``db``, in its own process group, once ``/health`` answers."""
    cmd = [sys.executable, "-m", "mlflow", "ui", "--backend-store-uri", f"sqlite:///{db}",
           "--host", "127.0.0.1", "--port", str(port), "--workers", "1"]
    # The job runner and its huey consumers (about 1.5 GB here) serve GenAI jobs (scorers, issue
    # detection); the runs pages need none of them.
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True, env=env)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"error: mlflow ui exited with code {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=5) as r:
                if r.status == 200:
                    return proc
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(1.0)
    stop_server(proc)
    raise SystemExit(f"error: mlflow ui did not answer within {timeout_s:.0f} s:\n{log.read_text()[-3000:]}")


def group_rss_gib(pgid: int) -> float | None:
    """Resident memory of a process group, from /proc (None where there is no /proc)."""
    total_kib = 0
    proc_dir = Path("/proc")
    if not proc_dir.is_dir():
        return None
    for entry in proc_dir.iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if os.getpgid(int(entry.name)) != pgid:
                continue
            for line in (entry / "status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total_kib += int(line.split()[1])
        except (OSError, ValueError):
            continue  # the process ended meanwhile
    return total_kib / 2**20


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM to the server's process group (uvicorn's worker with it), SIGKILL after 20 s."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=20)
    except ProcessLookupError:
        proc.wait(timeout=20)


def check(condition: bool, message: str) -> None:
    if not condition:
        raise CheckFailed(message)


def body_lines(page) -> list[str]:  # noqa: ANN001 - playwright's Page, an optional import
    return [line.strip() for line in page.inner_text("body").splitlines() if line.strip()]


def wait_for_runs(page, timeout_ms: int) -> int:  # noqa: ANN001
    """Wait until the runs list has loaded; the count its footer states ("20 matching runs").

    The footer says "0 matching runs" while the first page of runs is on its way, so this waits for a
    non-zero count (every check here expects runs) and then for the rows to render.
    """
    footer = page.get_by_text(re.compile(r"^[1-9]\d*\s+matching runs?$"))
    footer.first.wait_for(timeout=timeout_ms)
    page.wait_for_timeout(1500)
    return int(re.search(r"(\d+)", footer.first.inner_text()).group(1))


def listed_runs(page) -> list[str]:  # noqa: ANN001
    """Run names in the runs list, top to bottom (the grid renders every row of a short list)."""
    return [t.strip() for t in page.locator("a[href*='/runs/']").all_inner_texts() if t.strip()]


def groups_shown(page) -> list[str]:  # noqa: ANN001
    return [m.group(1) for line in body_lines(page) if (m := re.fullmatch(r"Group: (.+)", line))]


def chart_card(page, metric: str):  # noqa: ANN001, ANN201
    return page.locator("[data-testid='experiment-view-compare-runs-card']").filter(
        has=page.locator(f"h4[title='{metric}']"))


CARD = "[data-testid='experiment-view-compare-runs-card']"


def wait_for_charts(page, count: int, timeout_ms: int) -> None:  # noqa: ANN001
    """Wait until exactly ``count`` chart cards are shown, and for plotly to draw them."""
    page.wait_for_function(f"document.querySelectorAll(\"{CARD} h4\").length === {count}", timeout=timeout_ms)
    page.wait_for_timeout(2500)


def show_charts(page, timeout_ms: int, switch: bool = True) -> None:  # noqa: ANN001
    """Switch to the chart view (unless ``switch`` is False: already there) and put CHARTS_FILTER in the
    charts' search box."""
    if switch:
        page.locator("label:has(input[value='CHART'])").click()
    box = page.get_by_placeholder("Search metric charts")
    box.wait_for(timeout=timeout_ms)
    box.fill(CHARTS_FILTER)
    wait_for_charts(page, len(COMPARED_METRICS), timeout_ms)


def check_charts(page, facts: StudyFacts, timeout_ms: int) -> None:  # noqa: ANN001
    """The six judged metrics' charts, and a legend entry per group in the kl_after chart (waiting for the
    histories: on a large store the line charts load for tens of seconds)."""
    titles = sorted(page.locator(f"{CARD} h4").all_inner_texts())
    check(titles == sorted(COMPARED_METRICS), f"charts shown {titles}, expected {sorted(COMPARED_METRICS)}")
    kl = COMPARED_METRICS[1]
    deadline = time.monotonic() + timeout_ms / 1000
    while time.monotonic() < deadline and f"{facts.groups[-1]} ({kl})" not in chart_card(page, kl).inner_text():
        page.wait_for_timeout(1000)
    page.wait_for_timeout(2000)
    legend = chart_card(page, kl).inner_text().splitlines()
    missing = [g for g in facts.groups if f"{g} ({kl})" not in legend]
    check(not missing, f"the {kl} chart's legend lacks the groups {missing}: {legend}")


class FirstScreen:
    """Times a page's first screen: from ``goto`` to the end of the last data request (``/ajax-api/``,
    ``/graphql``) before a pause of ``quiet_ms`` with no data request in flight, started or ended, once
    the runs (and the charts, if asked) are shown. The pause ends the first screen: the UI refreshes the
    runs on its own every 30 s or so."""

    DATA = ("/ajax-api/", "/graphql")

    def __init__(self, page) -> None:  # noqa: ANN001
        self.page, self.requests, self.last_end, self.last_event, self.started = page, 0, 0.0, 0.0, 0.0
        self.in_flight: set[int] = set()
        page.on("request", self._start)
        page.on("requestfinished", self._end)
        page.on("requestfailed", self._end)

    def _data(self, request) -> bool:  # noqa: ANN001
        return any(part in request.url for part in self.DATA)

    def _start(self, request) -> None:  # noqa: ANN001
        if self._data(request):
            self.requests += 1
            self.in_flight.add(id(request))
            self.last_event = time.monotonic()

    def _end(self, request) -> None:  # noqa: ANN001
        if self._data(request):
            self.in_flight.discard(id(request))
            self.last_end = self.last_event = time.monotonic()

    def settle(self, timeout_ms: int, quiet_ms: int = 5000) -> float:
        """Wait for the pause (no data request in flight, none started or ended for ``quiet_ms``); seconds
        from the start to the last data request's end."""
        deadline = time.monotonic() + timeout_ms / 1000
        while time.monotonic() < deadline and (self.in_flight or time.monotonic() - self.last_event < quiet_ms / 1000):
            self.page.wait_for_timeout(250)
        return max(self.last_end, self.started) - self.started

    def open(self, link: str, charts: int | None, timeout_ms: int) -> float:
        self.requests = 0
        self.started = self.last_event = time.monotonic()
        self.page.goto(link)
        wait_for_runs(self.page, timeout_ms)
        if charts is not None:
            wait_for_charts(self.page, charts, timeout_ms)
        return self.settle(timeout_ms)


def shoot_chart(page, metric: str, shots: Shots, timeout_ms: int) -> None:  # noqa: ANN001
    """The chart of ``metric`` in the UI's full-screen view (the card's expand button)."""
    chart_card(page, metric).locator("button[data-component-id='fullscreen_button_chartcard']").click()
    dialog = page.get_by_role("dialog")
    dialog.wait_for(timeout=timeout_ms)
    page.mouse.move(0, 0)  # plotly's toolbar shows while the pointer is over the plot
    page.wait_for_timeout(2000)
    box = dialog.locator(".du-bois-light-modal-content")  # the modal's box, not the dimmed page around it
    shots.element(box.first if box.count() else dialog, f"chart_{metric}.png")
    page.keyboard.press("Escape")
    dialog.wait_for(state="hidden", timeout=timeout_ms)


def shrink(path: Path, colors: int) -> None:
    """Re-save a PNG with a palette of ``colors`` (0: leave it): UI screenshots have few colours, and a
    palette PNG is about 2.5 times smaller here with no visible change."""
    if colors:
        from PIL import Image  # Pillow comes with matplotlib, a project dependency

        with Image.open(path) as image:
            palette = image.convert("RGB").quantize(colors=colors, method=Image.Quantize.MEDIANCUT,
                                                    dither=Image.Dither.NONE)
        palette.save(path, optimize=True)
    print(f"  wrote {path} ({path.stat().st_size / 1024:.0f} KiB)")


@dataclass(frozen=True)
class Shots:
    """Where the screenshots go and how they are stored."""

    out: Path
    """The folder for the PNGs."""
    colors: int
    """Palette size (0: full colour)."""

    def page(self, page, name: str) -> None:  # noqa: ANN001 - playwright's Page
        page.screenshot(path=str(self.out / name))
        shrink(self.out / name, self.colors)

    def element(self, locator, name: str) -> None:  # noqa: ANN001 - playwright's Locator
        locator.screenshot(path=str(self.out / name))
        shrink(self.out / name, self.colors)


def run_checks(base: str, facts: StudyFacts, shots: Shots, chromium: str, timeout_ms: int) -> dict[str, float]:
    """Every check and screenshot; returns the first-screen times (s) of the saved views' links."""
    from playwright.sync_api import sync_playwright

    times: dict[str, float] = {}
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        page = None
        try:
            context = browser.new_context(viewport=VIEWPORT)
            context.set_default_timeout(timeout_ms)  # a page drawing many charts can take a while to answer
            context.add_init_script(CLOSE_ASSISTANT)
            page = context.new_page()

            link = runs_link(base, facts.experiment_id)
            print(f"runs_link: {link}")
            page.goto(link)
            count = wait_for_runs(page, timeout_ms)
            check(count == len(facts.trial_names),
                  f"runs_link lists {count} runs, the store has {len(facts.trial_names)} compared-arm seed runs")
            box = page.get_by_test_id("search-box").input_value()
            check(box == COMPARED_FILTER, f"the search box holds {box!r}, not the link's filter")
            names = listed_runs(page)  # the grid renders the rows in view (all of a short list)
            check(names and set(names) <= set(facts.trial_names),
                  f"runs_link shows {names[:5]}..., expected the compared arm's seed runs flat")
            check(" p=1 " in f" {names[0]} ", f"the first row is {names[0]!r}, not a p = 1 run")
            lines = body_lines(page)  # the sidebar differs: "Model registry" vs "Evaluation runs"
            check("Model registry" in lines and "Evaluation runs" not in lines,
                  "the page is not the model-training view of the runs")
            shots.page(page, "runs_link.png")

            page.get_by_role("button", name="Group by").click()
            page.get_by_role("menu").get_by_text(TAG_GROUP, exact=True).first.click()  # Tags come before Params
            page.keyboard.press("Escape")
            page.wait_for_timeout(1500)
            groups = groups_shown(page)
            check(groups == list(facts.groups), f"grouped by hand: groups {groups}, expected {list(facts.groups)}")
            shots.page(page, "runs_grouped.png")

            if facts.analysis_run_id is not None:
                # The documented way to the analysis run: table, grouping removed, search its role.
                page.locator("label:has(input[value='TABLE'])").click()
                page.locator(f"button:has-text('Group by: {TAG_GROUP}') span[role=button]").click()
                page.wait_for_timeout(1000)
                check(groups_shown(page) == [], "the x on 'Group by' left the grouping on")
                box = page.get_by_test_id("search-box")
                box.fill(f"tags.{TAG_ROLE} = '{ROLE_ANALYSIS}'")
                box.press("Enter")
                check(wait_for_runs(page, timeout_ms) == 1, "searching the analysis run found more than it")
                names = listed_runs(page)
                check(names == ["analysis"], f"searching tags.role = 'analysis' lists {names}")

            for controls, expected, stem in ((False, facts.groups, "saved_view"),
                                             (True, facts.control_groups, "controls_view")):
                for charts in (False, True):
                    # A fresh profile each time: nothing remembered, so everything comes from the saved view
                    # and the first screen is timed as a new visitor sees it.
                    context.close()
                    context = browser.new_context(viewport=VIEWPORT)
                    context.set_default_timeout(timeout_ms)
                    context.add_init_script(CLOSE_ASSISTANT)
                    page = context.new_page()
                    timer = FirstScreen(page)
                    link = saved_view_link(base, facts.experiment_id, charts=charts, controls=controls)
                    print(f"saved_view_link{' (controls)' if controls else ''}: {link}")
                    seconds = timer.open(link, None, timeout_ms)
                    if charts:  # the judged values' cards (those below the fold are drawn when scrolled to)
                        page.locator(f"{CARD} h4[title^='judged/']").first.wait_for(timeout=timeout_ms)
                        page.wait_for_timeout(1000)
                        seconds = timer.settle(timeout_ms)
                    times[f"{stem}_{'charts' if charts else 'table'}"] = seconds
                    print(f"  first screen: {seconds:.1f} s, {timer.requests} requests")
                    groups = groups_shown(page)
                    check(groups == list(expected), f"{stem}: groups {groups}, expected {list(expected)}")
                    check(any("viewing a shared view" in line for line in body_lines(page)),
                          f"{stem}: the UI shows no shared-view banner")
                    if charts:
                        titles = set(page.locator(f"{CARD} h4").evaluate_all(
                            "els => els.map(e => e.getAttribute('title') || e.innerText)"))
                        check(titles and titles <= set(facts.judged),
                              f"{stem}: charts {sorted(titles)}, expected judged values only")
                        shots.page(page, f"{stem}_charts.png")
                        if not controls:
                            # The per-update curves of the judged metrics, one search away. (Typed here rather
                            # than after grouping by hand: the chart view without a search draws every metric
                            # of every run, minutes of work for the browser on a large store.)
                            show_charts(page, timeout_ms, switch=False)
                            check_charts(page, facts, timeout_ms)
                            shots.page(page, "charts_grouped.png")
                            for metric in (COMPARED_METRICS[1], "eval_return"):
                                shoot_chart(page, metric, shots, timeout_ms)
                    else:
                        headers = [h.strip() for h in page.locator("[role=columnheader]").all_inner_texts()]
                        shown = list(dict.fromkeys(h for h in headers if h.startswith("judged/")))  # once each
                        check(shown and shown == list(facts.judged[:len(shown)]),
                              f"{stem}: the table's judged columns {shown}, expected them in the order {facts.judged}")
                        shots.page(page, f"{stem}_table.png")

            if facts.analysis_run_id is None:
                print("  no analysis run in the store: analysis_report.png skipped")
            else:
                link = run_link(base, facts.experiment_id, facts.analysis_run_id, "report.md")
                print(f"run_link (report): {link}")
                page.goto(link)
                page.get_by_role("heading", name=re.compile("Threshold report")).wait_for(timeout=timeout_ms)
                page.wait_for_timeout(1000)
                shots.page(page, "analysis_report.png")

            link = run_link(base, facts.experiment_id, facts.baseline_run_id)
            print(f"run_link (seed run): {link}")
            page.goto(link)
            page.get_by_text(TAG_REPRO_COMMAND, exact=True).first.click(timeout=timeout_ms)
            dialog = page.get_by_role("dialog")
            dialog.wait_for(timeout=timeout_ms)
            check(facts.baseline_command and facts.baseline_command in dialog.inner_text(),
                  f"the repro.command dialog shows {dialog.inner_text()!r}, not {facts.baseline_command!r}")
            shots.page(page, "repro_command.png")
        except Exception:
            if page is not None and not page.is_closed():
                page.screenshot(path=str(shots.out / "failed.png"))
                print(f"  page at the failure: {shots.out / 'failed.png'} ({page.url})", file=sys.stderr)
            raise
        finally:
            browser.close()
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--store", type=Path, default=Path("mlflow.db"), help="the study's sqlite file (read only)")
    parser.add_argument("--experiment", help="experiment name (default: the one with threshold seed runs)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images", help="folder for the PNGs")
    parser.add_argument("--port", type=int, default=0, help="port for mlflow ui on 127.0.0.1 (0: a free one)")
    parser.add_argument("--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser"),
                        help="the Chromium executable (default: chromium on PATH)")
    parser.add_argument("--server-timeout", type=float, default=300.0, help="seconds to wait for mlflow ui")
    parser.add_argument("--page-timeout", type=float, default=90.0, help="seconds to wait for each page")
    parser.add_argument("--colors", type=int, default=COLORS, help="PNG palette size, 0 for full colour")
    args = parser.parse_args(argv)
    if not args.store.is_file():
        parser.error(f"--store {args.store} is not a file (the study's sqlite file, e.g. mlflow.db)")
    if not args.chromium or not Path(args.chromium).exists():
        parser.error(f"--chromium {args.chromium!r}: no Chromium found (apt-get install chromium)")
    if not 0 <= args.colors <= 256:
        parser.error(f"--colors {args.colors} is not a palette size (1-256, or 0 for full colour)")
    if not 0 <= args.port <= 65535:
        parser.error(f"--port {args.port} is not a port number (0-65535)")
    try:
        import playwright  # noqa: F401
    except ImportError:
        parser.error("playwright is not importable: .venv/bin/python -m pip install playwright")
    args.out.mkdir(parents=True, exist_ok=True)

    with tempfile.TemporaryDirectory(prefix="ui_screenshots_") as tmp:
        db = Path(tmp) / "mlflow.db"
        shutil.copyfile(args.store, db)
        uri = f"sqlite:///{db}"
        facts = read_facts(uri, args.experiment)
        print(f"experiment {facts.experiment_id}: {len(facts.trial_names)} compared-arm seed runs, groups "
              f"{facts.groups}; the control arms' view: {facts.control_groups}")
        for key, value in saved_view_tags():
            MlflowClient(uri).set_experiment_tag(facts.experiment_id, key, value)
        port = args.port or free_port()
        started = time.monotonic()
        proc = start_server(db, port, Path(tmp) / "server.log", args.server_timeout)
        print(f"mlflow ui answered after {time.monotonic() - started:.0f} s on 127.0.0.1:{port}")
        try:
            times = run_checks(f"http://127.0.0.1:{port}", facts, Shots(args.out, args.colors), args.chromium,
                               int(args.page_timeout * 1000))
            print("first screen of each saved view (s): " + ", ".join(f"{k} {v:.1f}" for k, v in times.items()))
            rss = group_rss_gib(proc.pid)
            if rss is not None:
                print(f"mlflow ui held {rss:.2f} GiB after the checks")
        except CheckFailed as e:
            print(f"check failed: {e}", file=sys.stderr)
            return 1
        finally:
            stop_server(proc)
    print("every check passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
