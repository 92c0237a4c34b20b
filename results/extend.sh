#!/usr/bin/env bash
# Extends one committed study whose search_spaces/ENV.py now plans more seeds (a larger seeds max or
# budget), in the background, and commits its results after every wave: results/reproduce.sh with
# EXTEND=1 (the archive imported, the study continued with --extend), and each time the log shows that a
# wave ended (the next wave's "seeds ..." line, a budget stop, or the study's end), python -m
# study.results collect ENV, python -m study.results table and a git commit of results/ENV and the two
# tables. Nothing here runs in CI.
#
#   setsid nohup nice -n 19 results/extend.sh ENV > extend-ENV.out 2>&1 &
#
# Under Linux's autogroup scheduling (/proc/sys/kernel/sched_autogroup_enabled = 1) `nice` only orders the
# processes of one session: a study started with setsid would still take half the machine from a test run
# in another session. So when this script leads its own session, it sets its session's group to nice 19 too.
set -u
cd "$(dirname "$0")/.."
[ $# -eq 1 ] || { echo "usage: results/extend.sh ENV" >&2; exit 2; }
env=$1
WORK=${WORK:-results-work}
PY=${PY:-.venv/bin/python}
[ -f "search_spaces/$env.py" ] || { echo "error: no search_spaces/$env.py" >&2; exit 2; }
if [ "$(ps -o sid= -p $$ | tr -d ' ')" = "$$" ] && [ -w /proc/self/autogroup ]; then
  echo 19 > /proc/self/autogroup 2>/dev/null
fi
log="$WORK/$env/log.txt"
# A wave's "seeds ..." line is printed when the wave before it has ended and been analysed. Only those of
# this session count (after the last "command:" line reproduce.sh writes), and only once a trial of this
# session has reported progress: an extended study prints its first new wave's line at once, for a wave
# that ended in an earlier session (the log holds the earlier sessions' lines too: the import copies them).
ended() {
  awk '/command: /{p = 0; n = 0} /\[threshold\] trials /{p = 1} p && /\[threshold\] wave [0-9]+: seeds/{n++}
       END {print n + 0}' "$log" 2>/dev/null || echo 0
}
commit() {
  "$PY" -m study.results collect "$env" > /dev/null && "$PY" -m study.results table > /dev/null \
    || { echo "$(date -u +%FT%TZ) collect failed; the next wave retries"; return; }
  git add -A "results/$env" README.md results/README.md
  if git diff --cached --quiet -- "results/$env" README.md results/README.md; then
    echo "$(date -u +%FT%TZ) nothing new to commit"
  else
    git commit -q -m "results: $env extended, $1 (results/extend.sh)" -- "results/$env" README.md results/README.md \
      && echo "$(date -u +%FT%TZ) committed: $1"
  fi
}
EXTEND=1 results/reproduce.sh "$env" &
study=$!
seen=0
while kill -0 "$study" 2>/dev/null; do
  sleep 60
  now=$(ended)
  if [ "$now" -gt "$seen" ]; then
    seen=$now
    commit "a wave ended ($now in this session)"
  fi
done
wait "$study"
rc=$?
commit "the study's end (exit $rc)"
exit "$rc"
