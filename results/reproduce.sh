#!/usr/bin/env bash
# Runs the five default studies one after another, each in its own MLflow store and Tune folder under
# $WORK (default ./results-work), resuming any that an earlier run left unfinished, and logs every line
# with a UTC time stamp (the record's wave times come from these lines) plus the load average each minute;
# before a study's first start it saves the dry run's estimate (dry_run.txt) that its record compares with,
# and before an extension's first session dry_run_extend.txt.
#
#   nice -n 19 results/reproduce.sh [ENV ...]          # default: all five, cheapest first
#   python -m study.results collect ENV                 # then: archive, report and record into results/ENV
#
#   EXTEND=1 nice -n 19 results/reproduce.sh ENV       # a complete study whose search_spaces/ENV.py now plans
#                                                       # more seeds: imported and continued with --extend
#
# A study that finished writes $WORK/ENV/DONE and is skipped next time. Nothing here runs in CI.
set -u
cd "$(dirname "$0")/.."
WORK=${WORK:-results-work}
PY=${PY:-.venv/bin/python}
ENVS=("$@")
[ ${#ENVS[@]} -eq 0 ] && ENVS=(cartpole acrobot lunarlander halfcheetah hopper)
stamp() { perl -MPOSIX -ne 'BEGIN { $| = 1 } print strftime("%Y-%m-%dT%H:%M:%SZ ", gmtime), $_'; }
for env in "${ENVS[@]}"; do
  dir="$WORK/$env"
  mkdir -p "$dir"
  [ -e "$dir/DONE" ] && { echo "$env: done already ($dir/DONE)"; continue; }
  resume=()
  [ -d "$dir/ray_results/$env" ] && resume=(--resume)
  # A fresh WORK (another machine or session) continues from what results/ holds: a collected study
  # that is complete is skipped; an unfinished one is imported and resumed from its MLflow record alone,
  # with the logs of its earlier sessions.
  if [ ! -e "$dir/mlflow.db" ] && [ -f "results/$env/archive/manifest.json" ]; then
    if [ -z "${EXTEND:-}" ] && "$PY" -c "import json, sys; sys.exit(0 if json.load(open('results/$env/record.json'))['complete'] else 1)"; then
      echo "$env: complete in results/$env"; touch "$dir/DONE"; continue
    fi
    "$PY" -m records.archive import "results/$env/archive" --tracking-uri "sqlite:///$dir/mlflow.db" || exit 1
    cp results/"$env"/run/* "$dir"/ 2>/dev/null
    resume=(--resume)
  fi
  [ -n "${EXTEND:-}" ] && [ ${#resume[@]} -gt 0 ] && resume=(--extend)
  # The estimate the record compares the real times with: before a study's first start, and before the
  # first session of an extension (its power plan from the committed study, and the grown plan's cost).
  estimate=""
  [ ${#resume[@]} -eq 0 ] && estimate=dry_run.txt
  [ -n "${EXTEND:-}" ] && [ ! -e "$dir/dry_run_extend.txt" ] && estimate=dry_run_extend.txt
  if [ -n "$estimate" ]; then
    { echo "measured $(date -u +%FT%TZ), load $(cut -d' ' -f1-3 /proc/loadavg)"
      RAY_AUTH_MODE=disabled "$PY" -m study.run "search_spaces/$env.py" --dry-run 2>&1 | grep -v "settotalmass\|^$"
    } > "$dir/$estimate"
  fi
  (while sleep 60; do echo "load $(cut -d' ' -f1-3 /proc/loadavg)"; done) | stamp >> "$dir/load.log" &
  watcher=$!
  echo "command: $PY -m study.run search_spaces/$env.py --tracking-uri sqlite:///$dir/mlflow.db --storage-path $dir/ray_results ${resume[*]}" | stamp >> "$dir/log.txt"
  echo "git: $(git rev-parse HEAD)" | stamp >> "$dir/log.txt"
  RAY_AUTH_MODE=disabled "$PY" -u -m study.run "search_spaces/$env.py" --tracking-uri "sqlite:///$dir/mlflow.db" \
    --storage-path "$(realpath "$dir")/ray_results" "${resume[@]}" 2>&1 | stamp >> "$dir/log.txt"
  rc=${PIPESTATUS[0]}
  kill "$watcher" 2>/dev/null
  echo "exit: $rc" | stamp >> "$dir/log.txt"
  [ "$rc" -eq 0 ] && touch "$dir/DONE"
done
