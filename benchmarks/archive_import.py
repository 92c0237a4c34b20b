"""Time ``records.archive.import_archive`` on a committed archive into a fresh sqlite store, and fingerprint the
store it writes (so two versions of the import can be shown to write the same store).

    .venv/bin/python benchmarks/archive_import.py results/hopper/archive
    .venv/bin/python benchmarks/archive_import.py results/hopper/archive --module /tmp/archive_before.py
    .venv/bin/python benchmarks/archive_import.py results/hopper/archive --profile /tmp/import.prof

``--module``: import with another version of records/archive.py (e.g. ``git show REV:records/archive.py``),
loaded as a module from that file. The fingerprint is the SHA-256 of every metric point (source run id, key,
step, timestamp, value, is_nan, in the store's history order), every key's latest point, every param and
every tag but the import's own ids, sorted: equal fingerprints mean equal stores up to the new run ids.
"""

from __future__ import annotations

import argparse
import cProfile
import hashlib
import importlib.util
import os
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def fingerprint(db: Path) -> str:
    con = sqlite3.connect(db)
    source = dict(con.execute("select run_uuid, value from tags where key = 'archive.source_run_id'"))
    digest = hashlib.sha256()
    parts = []

    def mark(name: str) -> None:
        parts.append(f"{name} {digest.hexdigest()[:8]}")

    for table in ("metrics", "latest_metrics"):
        part = sorted((source[r], k, s, t, v, n) for r, k, s, t, v, n in con.execute(
            f"select run_uuid, key, step, timestamp, value, is_nan from {table}"))
        digest.update(repr(part).encode())
        mark(table)
    # the history order as the store returns it (MLflow orders by timestamp, step, value; ties by row)
    history = sorted((source[r], k, t, s, v, i) for r, k, s, t, v, i in con.execute(
        "select run_uuid, key, step, timestamp, value, rowid from metrics"))
    digest.update(repr([h[:5] for h in history]).encode())
    mark("order")
    for table in ("params", "tags"):
        part = sorted((source[r], k, source.get(v, v) if k == "mlflow.parentRunId" else v)
                      for r, k, v in con.execute(f"select run_uuid, key, value from {table}")
                      if k != "archive.source_run_id")
        digest.update(repr(part).encode())
        mark(table)
    digest.update(repr(sorted((source[r], n, s, a, b) for r, n, s, a, b in con.execute(
        "select run_uuid, name, status, start_time, end_time from runs"))).encode())
    mark("runs")
    print("cumulative fingerprints: " + ", ".join(parts))
    return digest.hexdigest()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("archive", type=Path)
    ap.add_argument("--module", type=Path, help="another records/archive.py to import with")
    ap.add_argument("--profile", type=Path, help="write a cProfile of the import here")
    ap.add_argument("--keep", type=Path, help="copy the store written here")
    args = ap.parse_args(argv)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    if args.module:
        spec = importlib.util.spec_from_file_location("archive_under_test", args.module)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)  # type: ignore[union-attr]
    else:
        from records import archive as module
    import logging

    logging.getLogger("mlflow").setLevel(logging.WARNING)
    logging.getLogger("alembic").setLevel(logging.WARNING)
    import pyarrow.parquet as pq

    points = pq.read_metadata(args.archive / "metrics.parquet").num_rows
    with tempfile.TemporaryDirectory() as tmp:
        db = Path(tmp) / "mlflow.db"
        uri = f"sqlite:///{db}"
        from mlflow.tracking import MlflowClient

        MlflowClient(uri).search_experiments()  # the schema's migrations, outside the timing
        profiler = cProfile.Profile() if args.profile else None
        start, cpu = time.perf_counter(), time.process_time()
        if profiler:
            profiler.enable()
        counts = module.import_archive(args.archive, uri)
        if profiler:
            profiler.disable()
            profiler.dump_stats(args.profile)
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
        print(f"{args.archive}: {counts}, {points} points in {seconds:.1f} s = {points / seconds:,.0f} points/s; "
              f"process CPU {cpu:.1f} s = {points / cpu:,.0f} points per CPU second "
              f"({args.module or 'records/archive.py'}; load average {os.getloadavg()[0]:.1f})")
        print(f"store fingerprint {fingerprint(db)}")
        if args.keep:
            import shutil

            shutil.copy(db, args.keep)
    return 0


if __name__ == "__main__":
    sys.exit(main())
