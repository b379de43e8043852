"""Prompt-calibration baseline: human keypoint frames and features, human data, a tiny end-to-end run, CLI."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from protos import motion
from protos.api_retarget import ProcessingOptions
from protos.errors import InvalidInput
from protos.human import HUMAN_JOINT_NAMES, HumanClip
from protos.robot_dataset import DATASET_SCHEMA
from protos.trajectory import RobotTrajectory
from services.cli import main
from services.common.kinematics.keypoints import feature_keypoint_poses
from services.common.motion_features import encode_human_features, human_keypoint_rotations, smpl22_positions
from services.prior.evaluation import calibration as bc
from services.prior.evaluation.embedding import EvaluatorTrainConfig, train_evaluator
from services.prior.sampling.pipeline import load_pipeline
from services.prior.training.data import MotionClip
from services.prior.training.loop import TRAIN_PRESETS
from services.retarget.formats import FormatOptions, read_clips
from services.retarget.processing import process_trajectory, slice_trajectory
from services.retarget.shards import write_pack
from tests.retarget.build_fixtures import enable_test_cache

torch.set_num_threads(1)


@pytest.fixture(scope="module", autouse=True)
def _jax_cache() -> None:
    enable_test_cache()


@pytest.fixture(scope="module")
def human_joints(demo_dir: Path) -> np.ndarray:
    """(T, 22, 3) SMPL-22 joints of a real demo human clip (OMOMO via intermimic) at 20 fps."""
    (clip,) = read_clips("intermimic", demo_dir / "omomo" / "sub3_largebox_003.pt", FormatOptions())
    clip = clip.resample(motion.FEATURE_FPS)
    pos = smpl22_positions(clip.joint_names, clip.positions)
    assert pos is not None
    return pos


def _assert_rotations(R: np.ndarray) -> None:
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, eye, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)


def test_human_frames_are_rotations_and_features_round_trip(human_joints: np.ndarray) -> None:
    R = human_keypoint_rotations(human_joints)
    assert R.shape == (*human_joints.shape, 3)
    _assert_rotations(R)
    # z of a joint's frame points along its bone (left hip → left knee)
    k = HUMAN_JOINT_NAMES.index
    bone = human_joints[:, k("left_knee")] - human_joints[:, k("left_hip")]
    cos = np.sum(R[:, k("left_hip"), :, 2] * bone, -1) / np.linalg.norm(bone, axis=-1)
    np.testing.assert_allclose(cos, 1.0, atol=1e-9)
    feats = encode_human_features(human_joints)
    assert feats.shape == (len(human_joints) - 1, motion.FEATURE_DIM) and np.isfinite(feats).all()
    canon = motion.canonicalize(human_joints, R)
    np.testing.assert_allclose(motion.decode_keypoints_np(feats), canon.positions[:-1], atol=1e-4)
    contact = feats[:, motion.FEATURE_SLICES["contact"]]
    assert set(np.unique(contact)) <= {0.0, 1.0} and contact.mean() > 0.2  # mostly standing


def test_human_frames_stay_proper_in_degenerate_poses(human_joints: np.ndarray) -> None:
    """Arms straight up (bone ∥ the arm's secondary axis) and sideways (∥ the left axis)."""
    k = HUMAN_JOINT_NAMES.index
    pose = np.repeat(human_joints[:1], 2, axis=0).copy()
    up = pose[0, k("spine3")] - pose[0, k("pelvis")]
    up /= np.linalg.norm(up)
    for side in ("left", "right"):
        sh = pose[0, k(f"{side}_shoulder")]
        pose[0, k(f"{side}_elbow")] = sh + 0.3 * up
        pose[0, k(f"{side}_wrist")] = sh + 0.55 * up
    left = pose[1, k("left_hip")] - pose[1, k("right_hip")]
    left /= np.linalg.norm(left)
    pose[1, k("left_knee")] = pose[1, k("left_hip")] + 0.4 * left  # leg kicked straight sideways
    R = human_keypoint_rotations(pose)
    assert np.isfinite(R).all()
    _assert_rotations(R)


def _dataset(root: Path, demo_g1_clip: RobotTrajectory, with_source: bool) -> Path:
    """A one-shard dataset whose windows' human is the demo G1 clip's keypoints / 0.75."""
    traj = slice_trajectory(demo_g1_clip, 0, demo_g1_clip.num_frames, meta={"retarget_scale": 0.75})
    kp, _ = feature_keypoint_poses(traj.root_pos, traj.root_quat, traj.joint_pos)
    human = HumanClip("h", HUMAN_JOINT_NAMES, kp / 0.75, traj.fps) if with_source else None
    opts = ProcessingOptions(window_frames=60, overlap_frames=20, min_frames=20)
    windows = process_trajectory(traj, "x:clip", opts, source=human)
    n = len(windows)
    write_pack(root / "shards" / "s.npz", windows, ["x"] * n, [1.0] * n, ["train"] * n)
    mean, std = motion.feature_statistics([w.features for w in windows])
    np.savez(root / "stats.npz", mean=mean, std=std)
    manifest = {"schema": DATASET_SCHEMA, "shards": [{"path": "shards/s.npz"}]}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def test_load_human_data(tmp_path: Path, demo_g1_clip: RobotTrajectory) -> None:
    data = bc.load_human_data(_dataset(tmp_path / "a", demo_g1_clip, True))
    assert len(data.clips) == 3 and data.retarget_scale == pytest.approx(0.75)
    assert data.subject_height_m == pytest.approx(1.32 / 0.75)
    assert all(c.features.shape[1] == motion.FEATURE_DIM for c in data.clips)
    assert data.mean.shape == data.std.shape == (motion.FEATURE_DIM,)
    with pytest.raises(InvalidInput, match="source keypoints") as exc:
        bc.load_human_data(_dataset(tmp_path / "b", demo_g1_clip, False))
    assert exc.value.field == "--dataset"


@pytest.fixture(scope="module")
def human_checkpoint(human_joints: np.ndarray, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ``tiny`` human-space model trained 20 steps on windows of the real human clip."""
    feats = encode_human_features(human_joints)
    clips = [MotionClip(feats[s : s + 64], ("a person lifts a box",)) for s in range(0, len(feats) - 40, 30)]
    mean, std = motion.feature_statistics([c.features for c in clips])
    data = bc.HumanData(clips, mean, std, 0.75)
    out = tmp_path_factory.mktemp("human") / "ck"
    return bc.train_human_model(data, out, replace(TRAIN_PRESETS["tiny"], steps=20), progress=False)


def test_tiny_end_to_end_report(
    tiny_checkpoint: Path, human_checkpoint: Path, feature_clips: list[MotionClip]
) -> None:
    meta = bc.read_human_meta(human_checkpoint)
    assert meta["space"] == "human" and meta["retarget_scale"] == pytest.approx(0.75)
    ev, _ = train_evaluator(feature_clips, EvaluatorTrainConfig(steps=3, batch_size=4))
    cfg = bc.CalibConfig(
        num_prompts=1,
        num_frames=60,
        scales=(1.2, 1.4),
        batch_size=2,
        robot_best_of=2,
        retarget_iterations=3,
        f_post_iterations=3,
        post_opt_iterations=3,
    )
    report = bc.run_baseline(
        load_pipeline(tiny_checkpoint),
        load_pipeline(human_checkpoint),
        ev,
        [c.features for c in feature_clips],
        meta["retarget_scale"],
        cfg,
    )
    assert report["schema"] == bc.REPORT_SCHEMA and report["scales"] == [1.2, 1.4]
    calib, robot = report["methods"]["prompt_calib"], report["methods"]["pre_retarget"]
    best = report["methods"]["pre_retarget_best_of"]
    for m in (calib, robot, best):
        assert {"fid", "control_l2_m", "valid_pct", "samples_per_valid", "wall_s", "filter_pass"} <= set(m)
        assert m["prompts"] == 1 and 0.0 <= m["valid_pct"] <= 100.0 and m["control_l2_m"] >= 0.0
        assert m["fid"] is None  # one kept trajectory per method: no covariance
        assert "target_error" in m["filter_pass"]
    assert calib["samples_drawn"] == 2 and robot["samples_drawn"] == 1 and best["samples_drawn"] == 2
    assert best["control_l2_m"] <= robot["control_l2_m"] + 1e-12
    (prompt,) = report["prompts"]
    errs = prompt["prompt_calib"]["control_l2_m_per_scale"]
    assert len(errs) == 2 and prompt["prompt_calib"]["control_l2_m"] == pytest.approx(min(errs))
    assert prompt["prompt_calib"]["best_scale"] in (1.2, 1.4)
    assert len(prompt["pre_retarget_best_of"]["control_l2_m_per_candidate"]) == 2
    table = bc.report_markdown(report)
    assert "Prompt-Calib." in table and "Pre-retargeting" in table


def test_retargeted_candidate_follows_the_human(human_joints: np.ndarray) -> None:
    """The shared solver puts the robot's wrists near the scaled human wrists.

    Same solve shape and options as the end-to-end test (one compilation for both).
    """
    canon = motion.canonicalize(human_joints, human_keypoint_rotations(human_joints))
    kp = canon.positions[None, :60]
    (traj,) = bc.retarget_human(kp, 0.7, ["x"], batch_size=2, iterations=3)
    assert traj.num_frames == 60 and traj.fps == motion.FEATURE_FPS
    robot = bc.robot_keypoints(traj)
    wrist = HUMAN_JOINT_NAMES.index("right_wrist")
    scale = traj.meta["retarget_scale"]
    err = np.linalg.norm(robot[:, wrist] - kp[0, :, wrist] * scale, axis=-1)
    assert err.mean() < 0.08


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--num-prompts", "0"], "--num-prompts"),
        (["--scales", "1.2,abc"], "--scales"),
        (["--scales", "0.01"], "--scales"),
        (["--task", "juggle"], "--task"),
        (["--num-frames", "10"], "--num-frames"),
        (["--batch-size", "0"], "--batch-size"),
        (["--robot-best-of", "0"], "--robot-best-of"),
        ([], "--human-checkpoint"),
    ],
)
def test_bad_arguments_exit_2_naming_the_flag(
    tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], field: str
) -> None:
    argv = ["prior", "baseline-calib", "--checkpoint", str(tiny_checkpoint), "--dataset", str(tmp_path)]
    assert main([*argv, "--out", str(tmp_path / "r.json"), *extra]) == 2
    assert field in capsys.readouterr().err


def test_robot_checkpoint_is_not_a_human_one(
    tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["prior", "baseline-calib", "--checkpoint", str(tmp_path / "nope"), "--dataset", str(tmp_path)]
    assert main([*argv, "--human-checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "r.json")]) == 2
    assert "--checkpoint" in capsys.readouterr().err
    argv[3] = str(tiny_checkpoint)
    assert main([*argv, "--human-checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "r.json")]) == 2
    assert "--human-checkpoint" in capsys.readouterr().err
