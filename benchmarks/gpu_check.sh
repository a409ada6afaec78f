#!/usr/bin/env bash
# The learner on a GPU (issue 52, point 3), as one JSON object on stdout:
#   - `rode bench learner --device cuda` at T150 and T400 (32 episodes x 8 agents): ms and
#     updates/s of one update, aten calls, and the loss against the padded and loop variants;
#   - a 100K-step 3s5z `rode train` (distributed: Ray gives the learner the GPU when the local
#     cluster has one, the actors stay on CPU): env steps/s and updates/s over the whole run.
#
#   benchmarks/gpu_check.sh              # from anywhere; the repo's .venv (make install)
#   STEPS=20000 benchmarks/gpu_check.sh  # a shorter run
#
# Needs an NVIDIA GPU and a CUDA build of torch: where torch sees none it stops at once with
# a message and exit status 1. Never part of CI.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
STEPS=${STEPS:-100000}

if ! "$BIN/python" -c "import sys, torch; sys.exit(not torch.cuda.is_available())"; then
    version=$("$BIN/python" -c "import torch; print(torch.__version__)")
    echo "gpu_check: torch $version sees no CUDA GPU here; run this on a machine with an" \
        "NVIDIA GPU and a CUDA build of torch" >&2
    exit 1
fi

out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
bench=("$BIN/rode" bench learner --device cuda --batch 32 --agents 8)
"${bench[@]}" --T 150 --repeats 10 >"$out/t150.json"
"${bench[@]}" --T 400 --repeats 5 >"$out/t400.json"

start=$(date +%s.%N)
if ! "$BIN/rode" train --map 3s5z --steps "$STEPS" --run-dir "$out/run" --name gpu-check \
    --registry "file://$out/registry" --quiet >"$out/train.log" 2>&1; then
    tail -n 20 "$out/train.log" >&2
    echo "gpu_check: the 3s5z run failed (its log's last lines above)" >&2
    exit 1
fi
end=$(date +%s.%N)

"$BIN/python" - "$out" "$start" "$end" "$STEPS" <<'EOF'
import json, sys
from pathlib import Path

out, start, end, steps = Path(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
last = json.loads((out / "run" / "metrics.jsonl").read_text().splitlines()[-1])
wall = end - start
print(json.dumps({
    "learner_T150": json.loads((out / "t150.json").read_text()),
    "learner_T400": json.loads((out / "t400.json").read_text()),
    f"train_3s5z_{steps}": {
        "wall_s": round(wall, 1),  # Ray start-up included
        "env_steps": last["env_steps"],
        "updates": last["learner_steps"],
        "env_steps_per_s": round(last["env_steps"] / wall, 1),
        "updates_per_s": round(last["learner_steps"] / wall, 2),
        "last_row_env_steps_per_s": round(last["steps_per_s"], 1),
    },
}, indent=1))
EOF
