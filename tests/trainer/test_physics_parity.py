"""The physics backends: MJX on the CPU device steps the env as MuJoCo C does, within float32.

Measured here (punch, 2 worlds with domain randomisation, the same seed, the same random actions
of std 0.3, 50 policy steps = 200 physics steps, two terminations on the way; the test prints its
figures with ``-s``): MJX is float32 and has its own collision and solver code, so its worlds
leave MuJoCo's by the foot contacts (the largest velocity errors are at the ankle pitch joints,
where impacts land), not by chaos: MuJoCo C against itself with its state rounded to float32
every policy step stays within 1e-6 rad and 3e-5 rad/s over the same 50 steps. The tolerances
below are about three times the measured figures (a float32 result may differ with the CPU's
vector units); done and time-out flags must agree exactly at every step, rewards closely.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from protos.errors import InvalidInput
from services.cli import main
from services.trainer.env import EnvConfig, G1TrackingEnv
from services.trainer.physics import RANDOMIZED_FIELDS, check_backend
from services.trainer.references import ReferenceBank
from services.trainer.tasks import make_task

PARITY_STEPS = 50
"""Policy steps compared (issue 18: ≥ 50)."""
ROOT_POS_TOL_M = 3e-2
"""Largest root position difference, m (measured 8.9e-3)."""
JOINT_POS_TOL_RAD = 0.15
"""Largest joint position difference, rad (measured 4.9e-2)."""
JOINT_POS_RMS_TOL_RAD = 3e-2
"""Largest RMS over joints of the joint position difference, rad (measured 9.0e-3)."""
JOINT_VEL_RMS_MEAN_TOL = 0.6
"""Mean over the steps of the RMS over joints of the joint velocity difference, rad/s (measured
0.21; single steps reach 0.86 rad/s RMS at foot impacts)."""
REWARD_TOL = 3e-2
"""Largest per-step reward difference (measured 8.8e-3; rewards are ~0.02–0.09 per step and −4 at
a termination)."""


def _pair(bank: ReferenceBank) -> list[G1TrackingEnv]:
    cfg = EnvConfig(randomize=True, adaptive_sampling=False)
    return [
        G1TrackingEnv(make_task("punch"), bank, 2, replace(cfg, backend=b), seed=1) for b in ("mujoco", "mjx")
    ]


def test_mjx_on_cpu_steps_like_mujoco(bank: ReferenceBank) -> None:
    ref, mjx = _pair(bank)
    try:
        # domain randomisation gave the two worlds different models: the batched fields are used
        assert not np.array_equal(ref.models[0].geom_friction, ref.models[1].geom_friction)
        g = torch.Generator().manual_seed(0)
        q, a = ref.scene.qpos_adr + 1, ref.scene.qvel_adr + 1 + ref.nq
        root, joint, joint_rms, vel_rms, reward, dones = [], [], [], [], [], 0
        for _ in range(PARITY_STEPS):
            action = torch.randn(2, ref.num_actions, generator=g) * 0.3
            _, r0, d0, x0 = ref.step(action)
            _, r1, d1, x1 = mjx.step(action)
            assert torch.equal(d0, d1) and torch.equal(x0["time_outs"], x1["time_outs"])
            dones += int(d0.sum())
            diff = ref.state - mjx.state
            root.append(np.abs(diff[:, 1:4]).max())
            joint.append(np.abs(diff[:, q]).max())
            joint_rms.append(np.sqrt((diff[:, q] ** 2).mean()))
            vel_rms.append(np.sqrt((diff[:, a] ** 2).mean()))
            reward.append(float((r0 - r1).abs().max()))
        figures = {
            "root_pos_max_m": max(root),
            "joint_pos_max_rad": max(joint),
            "joint_pos_rms_max_rad": max(joint_rms),
            "joint_vel_rms_mean": float(np.mean(vel_rms)),
            "joint_vel_rms_max": max(vel_rms),
            "reward_max": max(reward),
            "dones": dones,
        }
        print("parity", json.dumps({k: float(f"{v:.3g}") for k, v in figures.items()}))
        assert dones > 0  # the comparison crossed resets: both backends terminated the same worlds
        assert figures["root_pos_max_m"] < ROOT_POS_TOL_M
        assert figures["joint_pos_max_rad"] < JOINT_POS_TOL_RAD
        assert figures["joint_pos_rms_max_rad"] < JOINT_POS_RMS_TOL_RAD
        assert figures["joint_vel_rms_mean"] < JOINT_VEL_RMS_MEAN_TOL
        assert figures["reward_max"] < REWARD_TOL
    finally:
        ref.close()
        mjx.close()


def test_randomisation_changes_only_the_batched_fields(bank: ReferenceBank) -> None:
    """Every model field the env edits per world is one MJX holds per world."""
    for name in ("pick", "drawer_open"):
        env = G1TrackingEnv(make_task(name), bank, 4, EnvConfig(), seed=2)
        try:
            action = torch.zeros(4, env.num_actions)
            action[:, 27:] = 1.0  # closed hands: welds attach where a hand reaches an object
            for _ in range(30):
                env.step(action)
            base = env.scene.model
            changed = {
                f
                for f in dir(base)
                if not f.startswith("_")
                and isinstance(getattr(base, f), np.ndarray)
                and any(not np.array_equal(getattr(m, f), getattr(base, f)) for m in env.models)
            }
            assert changed and changed <= set(RANDOMIZED_FIELDS), changed - set(RANDOMIZED_FIELDS)
        finally:
            env.close()


def test_unrunnable_backends_and_devices_are_refused() -> None:
    check_backend("mujoco", "cpu")
    check_backend("mjx", "cpu")
    for backend, device, field in [
        ("bullet", "cpu", "backend"),
        ("mjx", "gpu", "device"),
        ("mujoco", "cuda:x", "device"),
    ]:
        with pytest.raises(InvalidInput) as info:
            check_backend(backend, device)
        assert info.value.field == field
    with pytest.raises(InvalidInput) as info:
        EnvConfig(backend="bullet")  # type: ignore[arg-type]
    assert info.value.field == "backend"
    if not torch.cuda.is_available():
        for backend in ("mujoco", "mjx"):
            with pytest.raises(InvalidInput, match="no CUDA") as info:
                check_backend(backend, "cuda:0")
            assert info.value.field == "device"


def test_train_with_mjx_on_cpu(
    reference_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    args = ["trainer", "train", "--task", "punch", "--references", str(reference_dir), "--iterations", "1"]
    args += [
        "--num-envs",
        "2",
        "--steps-per-env",
        "4",
        "--backend",
        "mjx",
        "--device",
        "cpu",
        "--out",
        str(run),
    ]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert Path(out["policy"]["onnx"]).is_file() and any(run.glob("model_*.pt"))
    progress = [json.loads(line) for line in (run / "progress.jsonl").read_text().splitlines()]
    assert progress[-1]["env_steps"] == 2 * 4 and np.isfinite(progress[-1]["mean_reward"])


def test_the_mjx_model_has_every_randomised_field() -> None:
    """A field renamed or dropped by MJX fails here rather than in the backend's constructor."""
    from mujoco import mjx

    from services.trainer.scene import build_scene_model

    model = mjx.put_model(build_scene_model(make_task("punch").objects()).model, impl="jax")
    assert [f for f in RANDOMIZED_FIELDS if not hasattr(model, f)] == []
