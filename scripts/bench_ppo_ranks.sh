#!/usr/bin/env bash
# PPO throughput on this machine's cores: one process with T physics threads (the reference) against
# R torchrun ranks of one thread each (rsl-rl's distributed mode over gloo), the same PPO batch per
# iteration (NUM_ENVS in all: NUM_ENVS / R per rank). Prints one JSON line with the env steps/s of
# both and their ratio. Usage: bash scripts/bench_ppo_ranks.sh REFERENCES_DIR
# (env: ITERATIONS=40 NUM_ENVS=256 RANKS=2 THREADS=2 TASK=punch OUT=/tmp/bench_ppo_ranks)
set -euo pipefail
refs=${1:?usage: bench_ppo_ranks.sh REFERENCES_DIR}
[ -d "$refs" ] || { echo "references: $refs is not a directory" >&2; exit 2; }
it=${ITERATIONS:-40}; envs=${NUM_ENVS:-256}; ranks=${RANKS:-2}; threads=${THREADS:-2}
task=${TASK:-punch}; out=${OUT:-/tmp/bench_ppo_ranks}
(( envs % ranks == 0 )) || { echo "NUM_ENVS ($envs) must divide by RANKS ($ranks)" >&2; exit 2; }
here=$(cd "$(dirname "$0")/.." && pwd); bin=$here/.venv/bin
rm -rf "$out"; mkdir -p "$out"
common=(--task "$task" --references "$refs" --iterations "$it" --root-cutoff-hz 2 --desired-kl 0.02)
"$bin/dreamctl" trainer train "${common[@]}" --num-envs "$envs" --threads "$threads" --out "$out/one" \
    > "$out/one.log" 2>&1
"$bin/torchrun" --standalone --nproc_per_node "$ranks" -m services.cli trainer train "${common[@]}" \
    --num-envs $((envs / ranks)) --threads 1 --out "$out/ranks" > "$out/ranks.log" 2>&1
"$bin/python" - "$out" "$envs" "$ranks" "$threads" <<'PY'
import json, statistics, sys
from pathlib import Path
out, envs, ranks, threads = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
def rate(run: str) -> tuple[float, float]:
    rows = [json.loads(x) for x in (out / run / "progress.jsonl").read_text().splitlines() if x.strip()]
    rows = rows[len(rows) // 4:]  # past start-up
    s = statistics.median(r["iteration_s"] for r in rows)
    steps = rows[-1]["env_steps"] - rows[-2]["env_steps"]
    return s, steps / s
s1, r1 = rate("one")
s2, r2 = rate("ranks")
print(json.dumps({"bench": "ppo_ranks", "num_envs": envs, "reference": f"1 process x {threads} threads",
                  "ours": f"{ranks} ranks x 1 thread", "reference_iteration_s": round(s1, 3),
                  "ranks_iteration_s": round(s2, 3), "reference_steps_per_s": round(r1),
                  "ranks_steps_per_s": round(r2), "ratio": round(r2 / r1, 3)}))
PY
