from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from protos.embodiment import g1
from protos.errors import InvalidInput
from protos.policy import PolicyFormat
from protos.robot import CMD_FLAG_DAMPING, CommandMsg, StateMsg, encode_command
from protos.trajectory import RobotTrajectory
from services.robot_gateway.policy_runner import load_policy
from services.robot_gateway.recording import KIND_COMMAND, Recorder
from services.robot_gateway.sources import PolicySource, RecordingSource, TrajectorySource


def test_policy_source_applies_the_action_semantics(exported_policy: dict[PolicyFormat, Path]) -> None:
    policy = load_policy(exported_policy["torchscript"], g1(), 50.0)
    source = PolicySource(policy)
    out = source.step(StateMsg(q=g1().default_pos.copy()))
    meta = policy.meta
    action = source.last_action
    expected = np.asarray(meta.default_joint_pos)
    expected[meta.action_indices] += np.asarray(meta.action_scale) * action[:27]
    np.testing.assert_allclose(out.q, expected)
    np.testing.assert_allclose(out.q[[13, 14]], meta.default_joint_pos[13:15])  # locked waist held
    assert set(out.hand_cmd.tolist()) <= {0.0, 1.0}
    source.reset()
    np.testing.assert_array_equal(source.last_action, 0.0)


def test_trajectory_source_resamples_to_the_control_rate() -> None:
    frames = 11  # 0.5 s at 20 fps
    q = np.linspace(0.0, 0.5, frames)[:, None] * np.ones((1, 29))
    clip = RobotTrajectory(
        fps=20.0, root_pos=np.zeros((frames, 3)), root_quat=np.tile([1.0, 0, 0, 0], (frames, 1)), joint_pos=q
    )
    source = TrajectorySource(clip, 50.0, g1())
    outs = []
    while (out := source.step(StateMsg())) is not None:
        outs.append(out.q[0])
    assert len(outs) == 26  # 0.5 s at 50 Hz, both ends included
    np.testing.assert_allclose(outs[0], 0.0)
    np.testing.assert_allclose(outs[-1], 0.5)
    np.testing.assert_allclose(source.initial_pose, 0.0)


def test_recording_source_skips_damping_commands(tmp_path: Path) -> None:
    path = tmp_path / "s.dcrec"
    with Recorder(path, {}) as rec:
        rec.write(KIND_COMMAND, encode_command(CommandMsg(seq=1, flags=CMD_FLAG_DAMPING)))
        for i in range(3):
            rec.write(KIND_COMMAND, encode_command(CommandMsg(seq=2 + i, q=np.full(29, float(i)))))
    source = RecordingSource(path)
    assert [source.step(StateMsg()).q[0] for _ in range(3)] == [0.0, 1.0, 2.0]  # type: ignore[union-attr]
    assert source.step(StateMsg()) is None
    empty = tmp_path / "e.dcrec"
    Recorder(empty, {}).close()
    with pytest.raises(InvalidInput, match="no non-damping command"):
        RecordingSource(empty)


def test_reference_tracking_policy_needs_and_plays_its_reference(tmp_path: Path) -> None:
    from protos.policy import (
        DEFAULT_OBSERVATION,
        OBSERVATION_TERMS,
        REFERENCE_FILE,
        ObsTerm,
        default_metadata,
    )
    from services.common.policy_export import build_rsl_rl_actor, export_rsl_rl_actor

    terms = [*DEFAULT_OBSERVATION] + [
        ObsTerm(name=n, size=OBSERVATION_TERMS[n]) for n in ("ref_joint_pos", "ref_root", "ref_hand_state")
    ]
    meta = default_metadata(g1(), task="punch").model_copy(update={"observation": terms})
    paths = export_rsl_rl_actor(build_rsl_rl_actor(meta), meta, tmp_path, formats=("torchscript",))
    with pytest.raises(InvalidInput, match="reference"):
        load_policy(paths["torchscript"], g1(), 50.0)
    frames = 30
    RobotTrajectory(
        fps=50.0,
        root_pos=np.tile([0.0, 0.0, 0.75], (frames, 1)),
        root_quat=np.tile([1.0, 0, 0, 0], (frames, 1)),
        joint_pos=np.tile(g1().default_pos, (frames, 1)),
    ).save(tmp_path / REFERENCE_FILE)
    policy = load_policy(paths["torchscript"], g1(), 50.0)
    assert policy.reference is not None and policy.reference.num_frames == frames
    source = PolicySource(policy)
    source.reset()
    for _ in range(3):
        source.step(StateMsg(q=g1().default_pos.copy()))
    assert source.builder.frame == 3 and source.last_obs.shape == (meta.obs_dim,)
    source.reset()
    assert source.builder.frame == 0


def test_a_residual_policy_offsets_the_reference_next_frame(tmp_path: Path) -> None:
    """``action_offset: reference``: targets = reference frame k+1 + scale · action (protos.policy)."""
    from protos.policy import (
        DEFAULT_OBSERVATION,
        OBSERVATION_TERMS,
        REFERENCE_FILE,
        ObsTerm,
        PolicyMetadata,
        default_metadata,
    )
    from services.common.policy_export import build_rsl_rl_actor, export_rsl_rl_actor

    robot = g1()
    plain = default_metadata(robot, task="punch")
    with pytest.raises(InvalidInput, match="action_offset"):
        PolicyMetadata.parse(plain.model_dump(by_alias=True) | {"action_offset": "reference"})
    terms = [*DEFAULT_OBSERVATION, ObsTerm(name="ref_joint_pos", size=OBSERVATION_TERMS["ref_joint_pos"])]
    meta = plain.model_copy(update={"observation": terms, "action_offset": "reference"})
    actor = build_rsl_rl_actor(meta)
    paths = export_rsl_rl_actor(actor, meta, tmp_path, formats=("torchscript",))
    frames = 5
    joints = np.tile(robot.default_pos, (frames, 1)) + np.linspace(0.0, 0.2, frames)[:, None]
    RobotTrajectory(
        fps=50.0,
        root_pos=np.tile([0.0, 0.0, 0.75], (frames, 1)),
        root_quat=np.tile([1.0, 0, 0, 0], (frames, 1)),
        joint_pos=joints,
    ).save(tmp_path / REFERENCE_FILE)
    source = PolicySource(load_policy(paths["torchscript"], robot, 50.0))
    source.reset()
    idx = np.asarray(meta.action_indices)
    scale = np.asarray(meta.action_scale)
    for k in range(frames + 1):
        out = source.step(StateMsg(q=robot.default_pos.copy()))
        ref = source.policy.reference
        assert ref is not None
        expected = ref.joint_pos[min(k + 1, frames - 1)][idx] + scale * source.last_action[: len(idx)]
        np.testing.assert_allclose(out.q[idx], expected, atol=1e-9)
        locked = np.setdiff1d(np.arange(len(robot.default_pos)), idx)
        np.testing.assert_allclose(out.q[locked], np.asarray(meta.default_joint_pos)[locked])


def test_an_autonomous_policy_loads_without_a_reference_and_offsets_the_default_pose(tmp_path: Path) -> None:
    from protos.policy import AUTONOMOUS_OBSERVATION, REFERENCE_FILE, PolicyMetadata, default_metadata
    from protos.task_command import TaskCommandSpec
    from services.common.policy_export import build_rsl_rl_actor, export_rsl_rl_actor

    robot = g1()
    raw = default_metadata(robot, task="punch").model_dump(by_alias=True) | {
        "observation": [t.model_dump() for t in AUTONOMOUS_OBSERVATION],
        "task_command": TaskCommandSpec(episode_s=0.04).model_dump(),  # 2 periods
    }
    meta = PolicyMetadata.parse(raw)
    paths = export_rsl_rl_actor(build_rsl_rl_actor(meta, seed=2), meta, tmp_path, formats=("torchscript",))
    assert not (tmp_path / REFERENCE_FILE).exists()
    policy = load_policy(paths["torchscript"], robot, 50.0)
    assert policy.reference is None and policy.meta.autonomous
    source = PolicySource(policy)
    np.testing.assert_allclose(source.initial_pose, meta.default_joint_pos)  # the ramp-in target
    source.reset()
    clock = dict(source.builder.layout)["clock"]
    phases = []
    for _ in range(3):
        out = source.step(StateMsg(q=robot.default_pos.copy()))
        expected = np.asarray(meta.default_joint_pos)
        expected[meta.action_indices] += np.asarray(meta.action_scale) * source.last_action[:27]
        np.testing.assert_allclose(out.q, expected)
        phases.append(float(source.last_obs[clock][0]))
    np.testing.assert_allclose(phases, [0.0, 0.5, 1.0], atol=1e-6)
    source.reset()
    source.step(StateMsg(q=robot.default_pos.copy()))
    assert source.last_obs[clock][0] == 0.0
