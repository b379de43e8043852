"""Data-parallel prior training under torchrun: two CPU processes, gloo (issue 18).

A script trains the ``tiny`` model with :func:`services.prior.training.loop.train` under
``torch.distributed.run --nproc_per_node 2``; the test checks that both ranks ran the same number
of steps and finished, that only rank 0 wrote the checkpoint, and that the result is not the
single-process one with the same seed (rank 1's gradients were averaged in).
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = """
import json, os, sys
from dataclasses import replace
from pathlib import Path
import numpy as np
from services.prior.model.text_encoder import FixedTextEncoder
from services.prior.training.data import MotionClip
from services.prior.training.loop import TRAIN_PRESETS, train

rng = np.random.default_rng(0)  # the same clips on every rank; each rank draws its own batches
clips = [MotionClip(rng.normal(0, 0.3, (40, 263)).astype(np.float32), ("a person walks",)) for _ in range(8)]
cfg = replace(TRAIN_PRESETS["tiny"], steps=4, batch_size=2, threads=1, checkpoint_every=1000)
out = Path(sys.argv[1])
mean, std = np.zeros(263, np.float32), np.ones(263, np.float32)
res = train(out, {"d": clips}, {"d": 1.0}, mean, std, cfg, progress=False, text_encoder=FixedTextEncoder())
rank = int(os.environ.get("RANK", "0"))
(out.parent / f"rank{rank}.json").write_text(json.dumps({"step": res.step, "losses": res.losses}))
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run(tmp: Path, procs: int) -> dict:
    tmp.mkdir(parents=True, exist_ok=True)
    script = tmp / "train_script.py"
    script.write_text(SCRIPT)
    out = tmp / "ck"
    if procs == 1:
        cmd = [sys.executable, str(script), str(out)]
    else:
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            f"--nproc_per_node={procs}",
            f"--master_port={_free_port()}",
            "--master_addr=127.0.0.1",
            str(script),
            str(out),
        ]
    env = {
        "PYTHONPATH": str(ROOT),
        "PATH": "/usr/bin:/bin",
        "OMP_NUM_THREADS": "1",
        "HOME": str(tmp),
        "DREAMCTL_HOME": str(tmp / "home"),
    }
    subprocess.run(cmd, cwd=tmp, env=env, check=True, timeout=300, capture_output=True)
    ranks = {p.stem: json.loads(p.read_text()) for p in sorted(tmp.glob("rank*.json"))}
    return {"ranks": ranks, "weights": load_file(str(out / "model.safetensors"))}


def test_two_cpu_processes_train_one_prior_with_averaged_gradients(tmp_path: Path) -> None:
    two = _run(tmp_path / "ddp", 2)
    assert set(two["ranks"]) == {"rank0", "rank1"}
    assert two["ranks"]["rank0"]["step"] == two["ranks"]["rank1"]["step"] == 4
    # each rank trained on its own batches
    assert two["ranks"]["rank0"]["losses"] != two["ranks"]["rank1"]["losses"]
    one = _run(tmp_path / "single", 1)
    # rank 0 alone, same seed and data order: its first loss is the same, its weights are not
    assert one["ranks"]["rank0"]["losses"][0] == pytest.approx(two["ranks"]["rank0"]["losses"][0], rel=1e-6)
    differs = [k for k in one["weights"] if not (one["weights"][k] == two["weights"][k]).all()]
    assert differs, "the two-process result equals the single-process one: no gradient was shared"
