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
else
  PY="${PYTHON:-$ROOT/.venv/bin/python}"
  export PYTHONPATH="$ROOT"
fi
export DREAMCTL_HOME="${DREAMCTL_HOME:-$ROOT/.gpu_home}"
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
run 200 "$PY" -m services.prior.evaluation.bench_device --device auto ${PRIOR_BENCH_ARGS:-}
run 200 "$PY" -m services.prior.evaluation.bench_device --device auto --mixed-precision ${PRIOR_BENCH_ARGS:-}
exit $status
