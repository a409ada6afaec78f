#!/usr/bin/env bash
# Run a command with every sweep trial on this machine paused, for a quiet benchmark beside the
# reproduction queue:  benchmarks/paused.sh [--max-s S] COMMAND...
# The trials (ray::ImplicitFunc.train) are stopped with SIGSTOP and continued when the command
# ends, or after S seconds (default 120) if it runs longer: pauses of 2-3 minutes or more
# have made Ray's keepalive give the trials' actors up (benchmarks/README.md, "Pausing a grid").
# PAUSED_PATTERN (a pgrep -f pattern) pauses other processes instead.
set -euo pipefail
max_s=120
if [[ ${1:-} == --max-s ]]; then max_s=$2; shift 2; fi
(( $# )) || { echo "usage: $0 [--max-s S] COMMAND..." >&2; exit 2; }
mapfile -t trials < <(pgrep -f "${PAUSED_PATTERN:-^ray::ImplicitFunc.train}" || true)
resume() { (( ${#trials[@]} )) && kill -CONT "${trials[@]}" 2>/dev/null || true; }
(( ${#trials[@]} )) && kill -STOP "${trials[@]}"
(sleep "$max_s" </dev/null >/dev/null 2>&1; resume; echo "paused.sh: trials continued after ${max_s} s" >&2) &
guard=$!
trap 'kill "$guard" 2>/dev/null || true; resume' EXIT
echo "paused.sh: ${#trials[@]} processes paused" >&2
"$@"
