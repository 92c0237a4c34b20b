"""How long the first screen of a study's saved view takes in the MLflow UI, for stores side by side.

    PYTHONPATH=DIR .venv/bin/python benchmarks/ui_first_screen.py before.db after.db [--repeats 2]

For each store (a sqlite file, copied to a temporary folder first; the given file is never written) it
starts ``mlflow ui`` as ``benchmarks/ui_screenshots.py`` does and opens, in a fresh browser profile each
time, the saved view ``threshold-by-p`` that the store's experiment holds (``study.ui.saved_view_link``'s
URL), in the table view and in the chart view. A first screen lasts from the page's ``goto`` to the end of
the last data request before a 5 s pause, once the runs are listed (and, in the chart view, the number
of charts has stopped changing): ``ui_screenshots.FirstScreen``. It prints one line per store, view and repeat: seconds,
requests, bytes received (as the responses state them), the charts shown.

A store imported from an archive written before ``study.views`` holds the saved view of that time
(grouped by ``subsample_fraction``, the six per-update charts); ``python -m study.views`` replaces it
with the judged values' view. Needs playwright and Chromium like ui_screenshots.py.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from mlflow.tracking import MlflowClient  # noqa: E402

from study.ui import SAVED_VIEW_KEY, SAVED_VIEW_TAG_PREFIX, saved_view_link  # noqa: E402
from ui_screenshots import (CARD, CLOSE_ASSISTANT, VIEWPORT, FirstScreen, free_port, start_server,  # noqa: E402
                            stop_server)


def view_of(uri: str) -> tuple[str, str, int]:
    """(experiment id, its saved view's charts filter, the charts it shows: 0 when unknown)."""
    client = MlflowClient(uri)
    for experiment in client.search_experiments():
        value = experiment.tags.get(SAVED_VIEW_TAG_PREFIX + SAVED_VIEW_KEY)
        if value:
            state = json.loads(json.loads(value)["state"])
            return experiment.experiment_id, state.get("chartsSearchFilter", ""), 0
    raise SystemExit(f"error: no experiment in {uri} holds the saved view {SAVED_VIEW_KEY!r}")


def measure(db: Path, repeats: int, chromium: str, timeout_ms: int, tmp: Path) -> list[str]:
    from playwright.sync_api import sync_playwright

    copy = tmp / f"{db.stem}.db"
    shutil.copyfile(db, copy)
    uri = f"sqlite:///{copy}"
    exp_id, charts_filter, _ = view_of(uri)
    port = free_port()
    proc = start_server(copy, port, tmp / f"{db.stem}.log", 300.0)
    lines = []
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
            try:
                for _ in range(repeats):
                    for charts in (False, True):
                        context = browser.new_context(viewport=VIEWPORT)
                        context.set_default_timeout(timeout_ms)
                        context.add_init_script(CLOSE_ASSISTANT)
                        page = context.new_page()
                        received = [0]
                        page.on("response", lambda r: received.__setitem__(0, received[0] + int(
                            r.headers.get("content-length", "0") or 0)))
                        timer = FirstScreen(page)
                        link = saved_view_link(f"http://127.0.0.1:{port}", exp_id, charts=charts)
                        seconds = timer.open(link, None, timeout_ms)
                        if charts:
                            # Then until the number of charts stops changing and the data requests pause.
                            last, stable = -1, 0
                            while stable < 3 and time.monotonic() - timer.started < timeout_ms / 1000:
                                n = page.locator(f"{CARD} h4").count()
                                stable, last = (stable + 1, n) if n == last and n else (0, n)
                                page.wait_for_timeout(1000)
                            seconds = timer.settle(timeout_ms)
                        shown = page.locator(f"{CARD} h4").count() if charts else 0
                        lines.append(f"{db.name}: {'charts' if charts else 'table '} {seconds:6.1f} s, "
                                     f"{timer.requests} requests, {received[0] / 2**20:.1f} MiB"
                                     + (f", {shown} charts (filter {charts_filter!r})" if charts else ""))
                        print(lines[-1], flush=True)
                        context.close()
            finally:
                browser.close()
    finally:
        stop_server(proc)
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stores", type=Path, nargs="+", help="sqlite files of study stores (read only)")
    parser.add_argument("--repeats", type=int, default=2, help="measurements per store and view")
    parser.add_argument("--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser"))
    parser.add_argument("--page-timeout", type=float, default=240.0, help="seconds to wait for each page")
    args = parser.parse_args(argv)
    for store in args.stores:
        if not store.is_file():
            parser.error(f"store {store} is not a file (a study's sqlite file, e.g. mlflow.db)")
    if not args.chromium or not Path(args.chromium).exists():
        parser.error(f"--chromium {args.chromium!r}: no Chromium found (apt-get install chromium)")
    if args.repeats < 1:
        parser.error(f"--repeats {args.repeats} is not a count >= 1")
    with tempfile.TemporaryDirectory(prefix="ui_first_screen_") as tmp:
        for store in args.stores:
            measure(store, args.repeats, args.chromium, int(args.page_timeout * 1000), Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
