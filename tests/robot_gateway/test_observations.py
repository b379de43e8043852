from __future__ import annotations

import math

import numpy as np
import pytest

from protos.embodiment import g1
from protos.errors import InvalidInput
from protos.policy import AUTONOMOUS_OBSERVATION, OBSERVATION_TERMS, ObsTerm, default_metadata
from protos.reference_motion import ReferenceMotion
from protos.robot import StateMsg
from protos.task_command import TaskCommandSpec
from protos.trajectory import RobotTrajectory
from services.robot_gateway import observations as obs


def _reference(frames: int = 20) -> ReferenceMotion:
    t = np.arange(frames) / 50.0
    traj = RobotTrajectory(
        fps=50.0,
        root_pos=np.stack([0.5 * t, 0 * t, 0.75 + 0 * t], 1),
        root_quat=np.tile([1.0, 0, 0, 0], (frames, 1)),
        joint_pos=np.tile(g1().default_pos, (frames, 1)) + t[:, None],
    )
    return ReferenceMotion.from_trajectory(traj, 50.0)


def _inputs(**state: object) -> obs.ObsInputs:
    ref = (_reference(), 0)
    return obs.ObsInputs(StateMsg(**state), np.arange(29.0), g1().default_pos, ref, phase=0.25)  # type: ignore[arg-type]


def test_terms_cover_the_protocol_contract() -> None:
    assert set(obs.TERMS) == set(OBSERVATION_TERMS)
    for name, fn in obs.TERMS.items():
        assert fn(_inputs()).shape == (OBSERVATION_TERMS[name],), name


def test_projected_gravity() -> None:
    np.testing.assert_allclose(obs.projected_gravity(_inputs()), [0, 0, -1], atol=1e-12)
    # pitched forward by 90° (nose down): gravity points along +x of the body
    quat = np.array([math.cos(math.pi / 4), 0, math.sin(math.pi / 4), 0])
    np.testing.assert_allclose(obs.projected_gravity(_inputs(imu_quat=quat)), [1, 0, 0], atol=1e-12)
    # unnormalised quaternions are normalised
    np.testing.assert_allclose(obs.projected_gravity(_inputs(imu_quat=2 * quat)), [1, 0, 0], atol=1e-12)


def test_joint_terms_are_relative_to_the_default_pose() -> None:
    robot = g1()
    x = _inputs(q=robot.default_pos + 0.1, dq=np.full(29, 2.0))
    np.testing.assert_allclose(obs.joint_pos_rel(x), 0.1)
    np.testing.assert_allclose(obs.joint_vel_rel(x), 2.0)


def test_quaternion_terms_fix_the_sign() -> None:
    x = _inputs(imu_quat=np.array([-1.0, 0, 0, 0]), object_pose=np.array([1, 2, 3, -1.0, 0, 0, 0]))
    np.testing.assert_allclose(obs.base_quat(x), [1, 0, 0, 0])
    np.testing.assert_allclose(obs.object_pose_b(x), [1, 2, 3, 1, 0, 0, 0])


def test_builder_follows_the_metadata_layout() -> None:
    meta = default_metadata(g1())
    builder = obs.ObservationBuilder(meta)
    layout = dict(builder.layout)
    assert list(layout) == [t.name for t in meta.observation]
    state = StateMsg(q=g1().default_pos.copy(), dq=np.full(29, 10.0), gyro=np.array([4.0, 0, 0]))
    vec = builder.build(state, np.ones(29))
    assert vec.dtype == np.float32 and vec.shape == (meta.obs_dim,)
    np.testing.assert_allclose(vec[layout["joint_vel_rel"]], 10.0 * 0.05)  # scaled
    np.testing.assert_allclose(vec[layout["base_ang_vel"]], [1.0, 0, 0])  # 4 * 0.25
    np.testing.assert_allclose(vec[layout["last_action"]], 1.0)
    np.testing.assert_allclose(vec[layout["projected_gravity"]], [0, 0, -1], atol=1e-7)


def test_builder_clips_and_rejects_unknown_terms() -> None:
    meta = default_metadata(g1()).model_copy(
        update={"observation": [ObsTerm(name="joint_vel_rel", size=29, clip=1.0)]}
    )
    vec = obs.ObservationBuilder(meta).build(StateMsg(dq=np.full(29, -5.0)), np.zeros(29))
    np.testing.assert_allclose(vec, -1.0)
    bad = meta.model_copy(update={"observation": [ObsTerm(name="height_scan", size=10)]})
    with pytest.raises(InvalidInput, match="height_scan"):
        obs.ObservationBuilder(bad)


def test_reference_terms_play_the_reference_in_time() -> None:
    ref = _reference()
    meta = default_metadata(g1()).model_copy(
        update={"observation": [ObsTerm(name="ref_joint_pos", size=87), ObsTerm(name="ref_root", size=30)]}
    )
    with pytest.raises(InvalidInput, match="reference"):
        obs.ObservationBuilder(meta)
    builder = obs.ObservationBuilder(meta, ref)
    first = builder.build(StateMsg(), np.zeros(29))
    second = builder.build(StateMsg(), np.zeros(29))
    # joints move 1 rad/s: +0.02 per frame; windows at 0, 5, 10 frames ahead
    np.testing.assert_allclose(first[:87].reshape(3, 29)[:, 0], [0.0, 0.1, 0.2], atol=1e-6)
    np.testing.assert_allclose(second[:87].reshape(3, 29)[:, 0], [0.02, 0.12, 0.22], atol=1e-6)
    root = first[87:].reshape(3, 10)
    np.testing.assert_allclose(root[:, 0], 0.75, atol=1e-6)  # height
    np.testing.assert_allclose(root[:, 1:4], [[0, 0, -1]] * 3, atol=1e-6)  # upright
    np.testing.assert_allclose(root[:, 4], 0.5, atol=1e-5)  # forward speed in the root frame
    builder.reset()
    np.testing.assert_allclose(builder.build(StateMsg(), np.zeros(29)), first)


def test_clock_counts_control_periods_from_reset_and_rests_at_one() -> None:
    spec = TaskCommandSpec(episode_s=0.1)  # 5 periods at 50 Hz
    meta = default_metadata(g1(), task="punch").model_copy(
        update={"observation": list(AUTONOMOUS_OBSERVATION), "task_command": spec}
    )
    builder = obs.ObservationBuilder(meta)
    clock = dict(builder.layout)["clock"]
    phases = [float(builder.build(StateMsg(), np.zeros(29))[clock][0]) for _ in range(8)]
    np.testing.assert_allclose(phases, [0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.0, 1.0], atol=1e-6)
    assert builder.t_s == pytest.approx(8 * 0.02) and builder.phase() == 1.0
    vec = builder.build(StateMsg(), np.zeros(29))
    np.testing.assert_allclose(vec[clock], [1.0, 0.0, 1.0], atol=1e-6)  # p, sin 2πp, cos 2πp
    builder.reset()
    np.testing.assert_allclose(builder.build(StateMsg(), np.zeros(29))[clock], [0.0, 0.0, 1.0], atol=1e-7)
    np.testing.assert_allclose(obs.clock(_inputs()), [0.25, 1.0, 0.0], atol=1e-12)


def test_clock_without_an_episode_length_is_refused() -> None:
    meta = default_metadata(g1()).model_copy(update={"observation": list(AUTONOMOUS_OBSERVATION)})
    with pytest.raises(InvalidInput, match="task_command"):
        obs.ObservationBuilder(meta)
    assert obs.ObservationBuilder(default_metadata(g1())).phase() is None
