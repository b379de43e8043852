"""Source-human columns of window packs: aligned with the robot windows, round-trip, old packs read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from protos.api_retarget import ProcessingOptions
from protos.human import HUMAN_JOINT_NAMES, HumanClip
from protos.robot_dataset import read_pack
from protos.trajectory import RobotTrajectory
from services.common.kinematics.keypoints import feature_keypoint_poses
from services.common.motion_features import smpl22_positions
from services.retarget.processing import process_trajectory, slice_trajectory
from services.retarget.shards import window_from_pack, write_pack
from tests.retarget.build_fixtures import enable_test_cache

SCALE = 0.75
OPTIONS = ProcessingOptions(window_frames=50, overlap_frames=10, min_frames=20)


@pytest.fixture(scope="module", autouse=True)
def _jax_cache() -> None:
    enable_test_cache()


@pytest.fixture(scope="module")
def robot_and_human(demo_g1_clip: RobotTrajectory) -> tuple[RobotTrajectory, HumanClip]:
    """The demo G1 clip as a 'retargeted' trajectory and a human whose joints are its keypoints / scale.

    The human lacks ``spine2`` (as mocap53 does), which ``smpl22_positions`` fills.
    """
    traj = slice_trajectory(demo_g1_clip, 0, demo_g1_clip.num_frames, meta={"retarget_scale": SCALE})
    kp, _ = feature_keypoint_poses(traj.root_pos, traj.root_quat, traj.joint_pos)
    names = tuple(n for n in HUMAN_JOINT_NAMES if n != "spine2")
    pos = kp[:, [HUMAN_JOINT_NAMES.index(n) for n in names]] / SCALE
    return traj, HumanClip("h", names, pos, traj.fps)


def test_smpl22_fill_and_missing() -> None:
    pos = np.random.default_rng(0).normal(size=(3, 21, 3))
    names = tuple(n for n in HUMAN_JOINT_NAMES if n != "spine2")
    full = smpl22_positions(names, pos)
    assert full is not None and full.shape == (3, 22, 3)
    k = HUMAN_JOINT_NAMES.index
    np.testing.assert_allclose(full[:, k("spine2")], 0.5 * (full[:, k("spine1")] + full[:, k("spine3")]))
    no_head = tuple(n for n in HUMAN_JOINT_NAMES if n != "head")
    assert smpl22_positions(no_head, pos) is None  # a leaf cannot be filled


def test_windows_keep_the_source_aligned(robot_and_human: tuple[RobotTrajectory, HumanClip]) -> None:
    traj, human = robot_and_human
    windows = process_trajectory(traj, "x:clip", OPTIONS, source=human)
    assert len(windows) == 3
    for w in windows:
        assert w.source_keypoints is not None and w.retarget_scale == SCALE
        assert w.source_keypoints.shape == (w.length + 1, 22, 3)
        t = w.trajectory
        kp, _ = feature_keypoint_poses(t.root_pos, t.root_quat, t.joint_pos)
        # the human is the robot / scale, so scaled back it lies on the robot's start-frame keypoints
        # (spine2, filled as the spine1–spine3 midpoint, is not a robot keypoint)
        keep = [i for i, n in enumerate(HUMAN_JOINT_NAMES) if n != "spine2"]
        np.testing.assert_allclose(w.source_keypoints[:, keep] * SCALE, kp[:, keep], atol=2e-3)
    assert all(w.source_keypoints is None for w in process_trajectory(traj, "x:clip", OPTIONS))


def test_pack_round_trip_and_old_packs(
    robot_and_human: tuple[RobotTrajectory, HumanClip], tmp_path: Path
) -> None:
    traj, human = robot_and_human
    with_src = process_trajectory(traj, "x:a", OPTIONS, source=human)
    without = process_trajectory(traj, "g1:b", OPTIONS)
    windows = [with_src[0], without[0], with_src[1]]
    path = write_pack(tmp_path / "p.npz", windows, ["x", "g1", "x"], [1.0] * 3)
    pack = read_pack(path)
    assert pack.arrays["source_keypoints"].dtype == np.float32
    assert [pack.has_source(i) for i in range(3)] == [True, False, True]
    for i, w in enumerate(windows):
        back = window_from_pack(pack, i)
        if w.source_keypoints is None:
            assert back.source_keypoints is None and back.retarget_scale is None
        else:
            assert back.source_keypoints is not None and back.retarget_scale == pytest.approx(SCALE)
            np.testing.assert_allclose(back.source_keypoints, w.source_keypoints, atol=1e-6)
    # a pack written before the columns existed still reads, with no sources
    with np.load(path, allow_pickle=False) as npz:
        old = {k: npz[k] for k in npz.files if k not in ("source_keypoints", "has_source", "retarget_scale")}
    np.savez(tmp_path / "old.npz", **old)  # type: ignore[arg-type]
    old_pack = read_pack(tmp_path / "old.npz")
    assert len(old_pack) == 3 and not any(old_pack.has_source(i) for i in range(3))
    assert old_pack.source_keypoints(0) is None and window_from_pack(old_pack, 0).source_keypoints is None
    np.testing.assert_array_equal(old_pack.features(2), pack.features(2))
