"""End to end: PPO iterations on a reference batch from disk, export, gateway acceptance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime
import torch

from protos.embodiment import g1
from protos.policy import REFERENCE_FILE, PolicyMetadata, check_against_robot
from services.robot_gateway.policy_runner import load_policy
from services.trainer.env import EnvConfig
from services.trainer.export import export_policy
from services.trainer.references import ReferenceBank
from services.trainer.tasks import make_task
from services.trainer.train import RunnerConfig, latest_checkpoint, train

SMALL = RunnerConfig(num_steps_per_env=8, save_interval=1)


def test_ppo_iterations_export_and_resume(bank: ReferenceBank, tmp_path: Path) -> None:
    run = tmp_path / "run"
    task = make_task("punch")
    runner = train(task, bank, run, iterations=2, num_envs=8, runner_cfg=SMALL)
    lines = [json.loads(x) for x in (run / "progress.jsonl").read_text().splitlines()]
    assert [p["iteration"] for p in lines] == [0, 1]
    assert lines[-1]["env_steps"] == 2 * 8 * 8
    assert all(np.isfinite(p["mean_reward"]) for p in lines)
    assert latest_checkpoint(run) == run / "model_1.pt"
    assert list(run.glob("events.out.tfevents.*"))

    out = run / "policy"
    paths = export_policy(runner.alg.get_policy(), task, EnvConfig(), bank, out)
    assert not (out / REFERENCE_FILE).exists()  # autonomous: nothing to replay at run time
    obs = torch.randn(16, PolicyMetadata.load(paths["torchscript"]).obs_dim)
    ts = torch.jit.load(str(out / "policy.pt"))
    session = onnxruntime.InferenceSession(str(out / "policy.onnx"), providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    for row in obs:
        expected = ts(row[None]).detach().numpy()
        got = session.run(None, {name: row[None].numpy()})[0]
        np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5)
    for path in paths.values():
        meta = PolicyMetadata.load(path)
        check_against_robot(meta, g1())
        assert meta.autonomous and meta.task_command is not None
        loaded = load_policy(path, g1(), 50.0)
        assert loaded.reference is None and loaded.info.action_dim == 29

    # resume: the run continues from its checkpoint and only does the remaining iteration
    train(task, bank, run, iterations=3, num_envs=8, runner_cfg=SMALL)
    lines = [json.loads(x) for x in (run / "progress.jsonl").read_text().splitlines()]
    assert [p["iteration"] for p in lines] == [0, 1, 2]
    assert lines[-1]["env_steps"] == 3 * 8 * 8
