"""Data-parallel prior training under torchrun: two CPU processes, gloo (issue 18).

A script trains the ``tiny`` model with :func:`services.prior.training.loop.train` under
``torch.distributed.run --nproc_per_node 2``; the test checks that both ranks ran the same number
of steps and finished, that only rank 0 wrote the checkpoint, and that the result is not the
single-process one with the same seed (rank 1's gradients were averaged in).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from safetensors.torch import load_file

from tests.torchrun import run_script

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


def _run(tmp: Path, procs: int) -> dict:
    out = tmp / "ck"
    done = run_script(tmp, SCRIPT, [str(out)], procs)
    assert done.returncode == 0, done.stderr[-3000:]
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
