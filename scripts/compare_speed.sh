#!/usr/bin/env bash
# Speed of this checkout against an older one, interleaved on the same machine.
#
#   bash scripts/compare_speed.sh OLD_CHECKOUT [REPEATS] [PROBE ARGS...]
#
# OLD_CHECKOUT is e.g. a worktree of the previous main with its own venv:
#   git worktree add ../base 3073221 && (cd ../base && bash scripts/setup.sh)
# Each repeat runs scripts/speed_probe.py (this checkout's copy) with OLD's venv, then with
# this one's, and prints one JSON line per run, prefixed by "old" or "new".
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
old="$(cd "$1" && pwd)"
repeats="${2:-2}"
shift $(( $# >= 2 ? 2 : 1 ))
for _ in $(seq "$repeats"); do
  for side in old new; do
    dir="$old"; [ "$side" = new ] && dir="$here"
    printf '%s ' "$side"
    "$dir/.venv/bin/python" "$here/scripts/speed_probe.py" "$@" 2>/dev/null | tail -n 1
  done
done
