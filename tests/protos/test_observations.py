"""Shared observation terms: batched == per-robot, reference windows, layout checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protos import observations as obs
from protos.embodiment import g1
from protos.errors import InvalidInput
from protos.policy import OBSERVATION_TERMS, REFERENCE_TERMS, ObsTerm
from protos.reference_motion import REFERENCE_OFFSETS_S, ReferenceMotion, quat_log_np
from protos.trajectory import RobotTrajectory


def _motion(frames: int = 60) -> ReferenceMotion:
    t = np.arange(frames) / 50.0
    yaw = 0.5 * t  # turning at 0.5 rad/s while walking forward at 0.4 m/s in its own frame
    traj = RobotTrajectory(
        fps=50.0,
        root_pos=np.stack([0.4 * np.sin(yaw) / 0.5, 0.4 * (1 - np.cos(yaw)) / 0.5, 0.7 + 0 * t], 1),
        root_quat=np.stack([np.cos(yaw / 2), 0 * t, 0 * t, np.sin(yaw / 2)], 1),
        joint_pos=np.tile(g1().default_pos, (frames, 1)),
        hand_state=np.stack([0 * t, (t > 0.5).astype(float)], 1),
    )
    return ReferenceMotion.from_trajectory(traj, 50.0)


def _sources(n: int, rng: np.random.Generator) -> obs.ObsSources:
    motion = _motion()
    return obs.ObsSources(
        imu_quat=rng.normal(size=(n, 4)),
        gyro=rng.normal(size=(n, 3)),
        q=rng.normal(size=(n, 29)),
        dq=rng.normal(size=(n, 29)),
        hand_state=rng.uniform(size=(n, 2)),
        object_pose=rng.normal(size=(n, 7)),
        last_action=rng.normal(size=(n, 29)),
        default_joint_pos=g1().default_pos,
        reference=motion.window(rng.integers(0, motion.num_frames, n)),
        phase=rng.uniform(size=n),
    )


def test_every_term_has_its_declared_size_and_batches() -> None:
    rng = np.random.default_rng(0)
    s = _sources(5, rng)
    assert set(obs.TERMS) == set(OBSERVATION_TERMS)
    layout = [ObsTerm(name=k, size=v) for k, v in OBSERVATION_TERMS.items()]
    batch = obs.build_observation(layout, s)
    assert batch.shape == (5, sum(OBSERVATION_TERMS.values())) and batch.dtype == np.float32
    for i in range(5):
        one = obs.ObsSources(
            imu_quat=s.imu_quat[i],
            gyro=s.gyro[i],
            q=s.q[i],
            dq=s.dq[i],
            hand_state=s.hand_state[i],
            object_pose=s.object_pose[i],
            last_action=s.last_action[i],
            default_joint_pos=s.default_joint_pos,
            reference=type(s.reference)(
                *(getattr(s.reference, f)[i] for f in ("joint_pos", "root", "hand_state"))
            ),
            phase=None if s.phase is None else s.phase[i],
        )
        np.testing.assert_allclose(obs.build_observation(layout, one), batch[i], rtol=1e-6)


def test_reference_root_terms() -> None:
    m = _motion()
    w = m.window(22)
    assert w.joint_pos.shape == (len(REFERENCE_OFFSETS_S), 29)
    np.testing.assert_allclose(w.root[:, 0], 0.7)
    np.testing.assert_allclose(w.root[:, 1:4], [[0, 0, -1]] * 3, atol=1e-9)
    np.testing.assert_allclose(w.root[:, 4:7], [[0.4, 0, 0]] * 3, atol=2e-3)  # forward in its own frame
    np.testing.assert_allclose(w.root[:, 7:10], [[0, 0, 0.5]] * 3, atol=1e-6)  # yaw rate
    np.testing.assert_allclose(w.hand_state[:, 1], [0, 1, 1])  # frames 22, 27, 32; closed after frame 25
    np.testing.assert_allclose(m.window(10_000).joint_pos, m.window(m.num_frames - 1).joint_pos)  # clamped
    np.testing.assert_allclose(quat_log_np(np.array([math.cos(0.5), 0, 0, math.sin(0.5)])), [0, 0, 1.0])


def test_unknown_term_and_missing_reference() -> None:
    s = _sources(2, np.random.default_rng(1))
    with pytest.raises(InvalidInput, match=r"observation\.0\.name"):
        obs.build_observation([ObsTerm(name="height_scan", size=4)], s)
    no_ref = obs.ObsSources(**{**s.__dict__, "reference": None})
    for name in REFERENCE_TERMS:
        with pytest.raises(ValueError, match="reference"):
            obs.build_observation([ObsTerm(name=name, size=OBSERVATION_TERMS[name])], no_ref)


def test_clock_is_the_episode_phase_and_rests_after_the_skill() -> None:
    s = _sources(3, np.random.default_rng(2))
    phase = obs.episode_phase(np.array([0.0, 1.0, 9.0]), 4.0)
    np.testing.assert_allclose(phase, [0.0, 0.25, 1.0])  # held at 1 after T
    clock = obs.clock(obs.ObsSources(**{**s.__dict__, "phase": phase}))
    np.testing.assert_allclose(clock, [[0, 0, 1], [0.25, 1, 0], [1, 0, 1]], atol=1e-12)
    with pytest.raises(ValueError, match="phase"):
        obs.clock(obs.ObsSources(**{**s.__dict__, "phase": None}))
    with pytest.raises(ValueError, match="episode_s"):
        obs.episode_phase(1.0, 0.0)
