"""The physics backends: MJX and MuJoCo Warp on the CPU step the env as MuJoCo C does, within float32.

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
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from protos.errors import InvalidInput
from services.cli import main
from services.trainer.bench import parity_config
from services.trainer.env import EnvConfig, G1TrackingEnv
from services.trainer.physics import RANDOMIZED_FIELDS, BackendName, check_backend
from services.trainer.references import ReferenceBank
from services.trainer.tasks import make_task

PARITY_STEPS = 50
"""Policy steps compared (issue 18: ≥ 50)."""


@dataclass(frozen=True)
class Tolerance:
    """How far a float32 backend may be from MuJoCo C over :data:`PARITY_STEPS` steps."""

    root_pos_m: float
    """Largest root position difference, m."""
    joint_pos_rad: float
    """Largest joint position difference, rad."""
    joint_pos_rms_rad: float
    """Largest RMS over joints of the joint position difference, rad."""
    joint_vel_rms_mean: float
    """Mean over the steps of the RMS over joints of the joint velocity difference, rad/s."""
    reward: float
    """Largest per-step reward difference (rewards are ~0.02–0.09 per step, −4 at a termination)."""


TOLERANCES = {
    # measured: root 8.9e-3 m, joints 4.9e-2 rad (RMS 9.1e-3), velocity RMS 0.22 rad/s on average
    # (0.83 at the worst step, a foot impact), rewards 8.8e-3
    "mjx": Tolerance(
        root_pos_m=3e-2, joint_pos_rad=0.15, joint_pos_rms_rad=3e-2, joint_vel_rms_mean=0.6, reward=3e-2
    ),
    # measured: root 6.0e-3 m, joints 3.5e-2 rad (RMS 8.0e-3), velocity RMS 0.19 rad/s on average
    # (0.71 at the worst step), rewards 7.3e-3
    "warp": Tolerance(
        root_pos_m=2e-2, joint_pos_rad=0.1, joint_pos_rms_rad=2.5e-2, joint_vel_rms_mean=0.6, reward=2.5e-2
    ),
}
"""Per backend: about three times the figures measured here (a float32 result may differ with the
CPU's vector units)."""


@pytest.mark.parametrize("backend", ["mjx", "warp"])
def test_a_gpu_backend_on_cpu_steps_like_mujoco(bank: ReferenceBank, backend: BackendName) -> None:
    cfg = parity_config()  # unclamped targets: see its docstring
    ref, other = (
        G1TrackingEnv(make_task("punch"), bank, 2, replace(cfg, backend=b), seed=1)
        for b in ("mujoco", backend)
    )
    tol = TOLERANCES[backend]
    try:
        # domain randomisation gave the two worlds different models: the batched fields are used
        assert not np.array_equal(ref.models[0].geom_friction, ref.models[1].geom_friction)
        g = torch.Generator().manual_seed(0)
        q, a = ref.scene.qpos_adr + 1, ref.scene.qvel_adr + 1 + ref.nq
        root, joint, joint_rms, vel_rms, reward, dones = [], [], [], [], [], 0
        for _ in range(PARITY_STEPS):
            action = torch.randn(2, ref.num_actions, generator=g) * 0.3
            _, r0, d0, x0 = ref.step(action)
            _, r1, d1, x1 = other.step(action)
            assert torch.equal(d0, d1) and torch.equal(x0["time_outs"], x1["time_outs"])
            dones += int(d0.sum())
            diff = ref.state - other.state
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
        print("parity", backend, json.dumps({k: float(f"{v:.3g}") for k, v in figures.items()}))
        assert dones > 0  # the comparison crossed resets: both backends terminated the same worlds
        assert figures["root_pos_max_m"] < tol.root_pos_m
        assert figures["joint_pos_max_rad"] < tol.joint_pos_rad
        assert figures["joint_pos_rms_max_rad"] < tol.joint_pos_rms_rad
        assert figures["joint_vel_rms_mean"] < tol.joint_vel_rms_mean
        assert figures["reward_max"] < tol.reward
    finally:
        ref.close()
        other.close()


def test_randomisation_changes_only_the_batched_fields(bank: ReferenceBank) -> None:
    """Every model field the env edits per world is one the GPU backends hold per world."""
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
    check_backend("warp", "cpu")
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
        for backend in ("mujoco", "mjx", "warp"):
            with pytest.raises(InvalidInput, match="no CUDA") as info:
                check_backend(backend, "cuda:0")
            assert info.value.field == "device"


@pytest.mark.parametrize("backend", ["mjx", "warp"])
def test_train_with_a_gpu_backend_on_cpu(
    reference_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], backend: str
) -> None:
    run = tmp_path / "run"
    args = ["trainer", "train", "--task", "punch", "--references", str(reference_dir), "--iterations", "1"]
    args += ["--num-envs", "2", "--steps-per-env", "4", "--backend", backend, "--device", "cpu"]
    assert main([*args, "--out", str(run)]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert Path(out["policy"]["onnx"]).is_file() and any(run.glob("model_*.pt"))
    progress = [json.loads(line) for line in (run / "progress.jsonl").read_text().splitlines()]
    assert progress[-1]["env_steps"] == 2 * 4 and np.isfinite(progress[-1]["mean_reward"])


def test_the_gpu_models_have_the_randomised_fields() -> None:
    """A field renamed or dropped by MJX fails here rather than in the backend's constructor; Warp
    holds all but ``dof_M0`` (not a Warp model field), each with a per-world leading dimension."""
    from mujoco import mjx

    from services.trainer.scene import build_scene_model

    model = mjx.put_model(build_scene_model(make_task("punch").objects()).model, impl="jax")
    assert [f for f in RANDOMIZED_FIELDS if not hasattr(model, f)] == []
    import mujoco_warp

    fields = {f: t for f, t in ((f.name, f.type) for f in mujoco_warp.Model.__dataclass_fields__.values())}
    assert [f for f in RANDOMIZED_FIELDS if f not in fields] == ["dof_M0"]
    assert all(fields[f].shape[0] == "*" for f in RANDOMIZED_FIELDS if f in fields)


@pytest.mark.parametrize("backend", ["mjx", "warp"])
def test_bench_prints_both_backends_and_the_parity(
    backend: str, reference_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """On the test clips (those of the parity test) the bench's figure shows the same agreement."""
    args = ["bench", "trainer", "--backend", backend, "--device", "cpu", "--envs", "2", "--threads", "1"]
    assert main([*args, "--seconds", "0.2", "--references", str(reference_dir)]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["backend"] == backend and line["envs"] == 2 and line["parity_steps"] == 50
    assert line["mujoco_steps_per_s"] > 0 and line[f"{backend}_steps_per_s"] > 0
    assert line["parity_dones_agree"] is True and line["parity_joint_vel_rms_mean"] < 1.0


@pytest.mark.parametrize("backend", ["mjx", "warp"])
def test_the_last_step_reaches_torch_on_the_backends_device(
    bank: ReferenceBank, backend: BackendName
) -> None:
    """``last_torch`` (DLPack / ``wp.to_torch``) holds what the env read from the step."""
    env = G1TrackingEnv(make_task("punch"), bank, 2, EnvConfig(backend=backend, randomize=False), seed=0)
    try:
        env.step(torch.zeros(2, env.num_actions))
        assert (env.episode_length_buf == 1).all()  # no reset wrote over the step's state
        state, sensors = env.physics.last_torch()  # type: ignore[attr-defined]
        assert state.device.type == "cpu" and state.shape == env.state.shape
        assert np.array_equal(state.numpy().astype(np.float64), env.state)
        assert np.array_equal(sensors.numpy().astype(np.float64), env.sensors)
    finally:
        env.close()
