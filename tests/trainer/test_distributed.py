"""Data-parallel PPO under torchrun: two CPU processes, gloo, rsl-rl's distributed PPO (issue 18).

A script trains Punch for 2 iterations with :func:`services.trainer.train.train` under
``torch.distributed.run --nproc_per_node 2``. Each rank steps its own env shard with its own seed,
so without the gradient all-reduce the two actors would drift apart; the test checks that they
end bit-identical, that the result differs from one process with the same seed (rank 1's
gradients were averaged in), and that rank 0 alone logged each iteration once, counting both
ranks' env steps.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from tests.torchrun import run_script

SCRIPT = """
import os, sys
from pathlib import Path
import torch
from services.trainer.env import EnvConfig
from services.trainer.references import ReferenceBank, load_trajectories
from services.trainer.tasks import make_task
from services.trainer.train import RunnerConfig, train

torch.set_num_threads(1)
refs, out = Path(sys.argv[1]), Path(sys.argv[2])
bank = ReferenceBank.from_trajectories(load_trajectories(refs), 50.0)
cfg = RunnerConfig(num_steps_per_env=8, save_interval=1)
runner = train(make_task("punch"), bank, out, 2, 4, EnvConfig(threads=1), cfg)
rank = int(os.environ.get("RANK", "0"))
params = torch.cat([p.detach().flatten() for p in runner.alg.actor.parameters()])
torch.save(params, out.parent / f"rank{rank}.pt")
"""


def _run(tmp: Path, refs: Path, procs: int) -> tuple[dict[str, torch.Tensor], list[dict]]:
    out = tmp / "run"
    done = run_script(tmp, SCRIPT, [str(refs), str(out)], procs)
    assert done.returncode == 0, done.stderr[-3000:]
    ranks = {p.stem: torch.load(p, weights_only=True) for p in sorted(tmp.glob("rank*.pt"))}
    progress = [json.loads(x) for x in (out / "progress.jsonl").read_text().splitlines() if x.strip()]
    return ranks, progress


def test_two_cpu_processes_train_one_policy_with_all_reduced_gradients(
    tmp_path: Path, reference_dir: Path
) -> None:
    ranks, progress = _run(tmp_path / "ddp", reference_dir, 2)
    assert set(ranks) == {"rank0", "rank1"}
    assert torch.equal(ranks["rank0"], ranks["rank1"])  # the same policy on both ranks
    assert [p["iteration"] for p in progress] == [0, 1]  # rank 0 alone logs, once per iteration
    assert [p["env_steps"] for p in progress] == [2 * 4 * 8, 2 * 2 * 4 * 8]  # both shards counted
    assert sorted(q.name for q in (tmp_path / "ddp" / "run").glob("model_*.pt"))
    alone, _ = _run(tmp_path / "one", reference_dir, 1)
    assert not torch.equal(alone["rank0"], ranks["rank0"])  # rank 1's gradients were averaged in
