#!/usr/bin/env bash
# On the GPU machine (Python 3.12 + CUDA torch + CUDA JAX preinstalled, no package index), after
# `bash scripts/fetch_gpu_wheels.sh` here and carrying .gpu_wheels there:
#     bash scripts/gpu_bench.sh            # < 8 min; one JSON line per figure on stdout
# Here (no .gpu_wheels, or NO_GPU_WHEELS=1) it runs on this machine's venv: the CPU fallback.
# Each figure runs ours (the device) and the CPU on the same input and prints their ratio.
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
if [ -d .gpu_wheels/wheels ] && [ -z "${NO_GPU_WHEELS:-}" ]; then
  PY="${PYTHON:-python3}"
  SITE="$ROOT/.gpu_site"
  # Wheels are zip files: unpack them (no pip, no index needed), then the G1 model.
  "$PY" - "$SITE" .gpu_wheels <<'PYEOF' || exit 1
import sys, zipfile
from pathlib import Path

site, src = Path(sys.argv[1]), Path(sys.argv[2])
site.mkdir(parents=True, exist_ok=True)
for archive in [*sorted((src / "wheels").glob("*.whl")), src / "g1_assets.zip"]:
    with zipfile.ZipFile(archive) as z:
        z.extractall(site)
print(f"unpacked {len(list((src / 'wheels').glob('*.whl')))} wheels and the G1 model into {site}", file=sys.stderr)
PYEOF
  export PYTHONPATH="$SITE:$ROOT"
  REF="$ROOT/.gpu_wheels/reference.npz"
else
  PY="${PYTHON:-$ROOT/.venv/bin/python}"
  export PYTHONPATH="$ROOT"
  REF="${DREAMCTL_HOME:-$HOME/.dreamctl}/data/demo/g1/whole_body_tracking/sub3_largebox_003_mj.npz"
fi
QUICK="${QUICK:-}"  # QUICK=1: tiny sizes (checking the script itself on a CPU)
if [ -n "$QUICK" ]; then
  ENVS="2 4"; PPO_ENVS=4; PRIOR_BENCH_ARGS="${PRIOR_BENCH_ARGS:-} --quick"; SECONDS_PER=1
else
  ENVS="1024 4096 8192"; PPO_ENVS=4096; SECONDS_PER=5
fi
export DREAMCTL_HOME="${DREAMCTL_HOME:-$ROOT/.gpu_home}"
mkdir -p "$DREAMCTL_HOME"
"$PY" - <<'PYEOF'
import json, platform
import torch
cuda = torch.cuda.is_available()
print(json.dumps({
    "figure": "machine", "python": platform.python_version(), "torch": torch.__version__, "cuda": cuda,
    "device_name": torch.cuda.get_device_name(0) if cuda else platform.processor() or "cpu",
    "gpus": torch.cuda.device_count(),
}), flush=True)
PYEOF
status=0
run() {  # run LIMIT_S CMD...: a figure that fails or times out prints an error line, the rest go on
  local limit=$1; shift
  if ! timeout "$limit" "$@"; then
    echo "{\"figure\": \"error\", \"command\": \"$*\", \"limit_s\": $limit}"
    status=1
  fi
}
DEVICE=$("$PY" -c "import torch; print('cuda' if torch.cuda.is_available() else 'cpu')")
# 1. MJX env steps/s at each world count, against the MuJoCo C backend on this machine's cores
run 240 "$PY" -m services.cli bench trainer --backend mjx --device "$DEVICE" --envs $ENVS \
  --seconds "$SECONDS_PER" --references "$REF"
# 2. one PPO iteration's wall time at PPO_ENVS envs: MJX on the device, then MuJoCo C on the CPU
ppo() {  # ppo BACKEND DEVICE: 2 iterations (the first includes compilation); prints the second
  local out="$DREAMCTL_HOME/runs/gpu-bench-ppo-$1"
  rm -rf "$out"
  local rc=0
  "$PY" -m services.cli trainer train --task punch --references "$REF" --backend "$1" --device "$2" \
    --num-envs "$PPO_ENVS" --iterations 2 --out "$out" > "$DREAMCTL_HOME/ppo-$1.log" 2>&1 || rc=$?
  # the ONNX export after training needs onnx/onnxscript (17 MB, not carried): the timing stands
  "$PY" - "$out/progress.jsonl" "$1" "$2" "$PPO_ENVS" "$rc" <<'PYEOF'
import json, sys
rows = [json.loads(x) for x in open(sys.argv[1]) if x.strip()]
assert len(rows) == 2, f"expected 2 iterations, got {len(rows)}"
print(json.dumps({"figure": "ppo_iteration_s", "backend": sys.argv[2], "device": sys.argv[3],
                  "envs": int(sys.argv[4]), "iteration_s": rows[-1]["iteration_s"],
                  "first_iteration_s": rows[0]["iteration_s"], "train_exit_code": int(sys.argv[5])}),
      flush=True)
PYEOF
}
export -f ppo
export PY REF PPO_ENVS
run 200 bash -c 'ppo mjx "$0"' "$DEVICE"
run 120 bash -c 'ppo mujoco cpu'
# 3. the prior: training steps/s and fast-preset s/sample on the device against the CPU
run 150 "$PY" -m services.prior.evaluation.bench_device --device auto ${PRIOR_BENCH_ARGS:-}
exit $status
