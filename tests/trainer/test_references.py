"""Reference smoothing: a zero-phase low-pass that keeps the motion and removes jitter."""

from __future__ import annotations

import numpy as np

from protos.embodiment import g1
from protos.trajectory import RobotTrajectory
from services.trainer.references import ReferenceBank, gaussian_lowpass, smooth_trajectory


def test_lowpass_keeps_slow_motion_and_removes_jitter() -> None:
    fps = 50.0
    t = np.arange(200) / fps
    slow = np.sin(2 * np.pi * 1.0 * t)
    jitter = 0.2 * np.sin(2 * np.pi * 20.0 * t)
    out = gaussian_lowpass((slow + jitter)[:, None], 6.0, fps)[:, 0]
    inner = slice(20, -20)
    # 1 Hz passes, 20 Hz is gone, and no lag (one frame of lag alone would be a 0.12 error)
    assert np.abs(out[inner] - slow[inner]).max() < 0.03
    half = gaussian_lowpass(np.sin(2 * np.pi * 6.0 * t)[:, None], 6.0, fps)[20:-20, 0]
    assert 0.6 < np.abs(half).max() < 0.8  # half power (≈ 0.707 amplitude) at the cutoff


def test_smoothed_trajectory_is_valid_and_bank_uses_it() -> None:
    rng = np.random.default_rng(0)
    n = 120
    robot = g1()
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)) + rng.normal(0, 0.02, (n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    quat[::2] *= -1.0  # the same rotations with alternating signs
    joints = np.clip(robot.default_pos + rng.normal(0, 0.3, (n, 29)), robot.pos_lower, robot.pos_upper)
    traj = RobotTrajectory(
        fps=50.0, root_pos=np.tile([0.0, 0.0, 0.78], (n, 1)), root_quat=quat, joint_pos=joints
    )
    smooth = smooth_trajectory(traj, 6.0)
    np.testing.assert_allclose(np.linalg.norm(smooth.root_quat, axis=1), 1.0, atol=1e-9)
    assert (
        np.abs(np.diff(smooth.joint_pos, 2, axis=0)).mean() < 0.2 * np.abs(np.diff(joints, 2, axis=0)).mean()
    )
    assert (smooth.joint_pos >= robot.pos_lower).all() and (smooth.joint_pos <= robot.pos_upper).all()

    def angle_from_identity(q: np.ndarray) -> np.ndarray:
        return 2 * np.arccos(np.clip(np.abs(q[:, 0]), 0, 1))

    # sign flips did not average the orientation away; the noise around identity shrank
    assert angle_from_identity(smooth.root_quat).max() < 0.1
    assert angle_from_identity(smooth.root_quat).mean() < angle_from_identity(traj.root_quat).mean()
    raw = ReferenceBank.from_trajectories([traj], 50.0, cutoff_hz=None)
    filtered = ReferenceBank.from_trajectories([traj], 50.0)
    np.testing.assert_allclose(raw.joint_pos, joints)
    assert np.abs(filtered.joint_vel).max() < np.abs(raw.joint_vel).max()
