"""`dreamctl prior sample` end to end: constraints parsed, one RobotTrajectory per sample."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from protos import embodiment
from protos.trajectory import RobotTrajectory
from services.cli import main
from services.common.kinematics.keypoints import frame_poses
from services.prior.cli import parse_constraint


def test_sample_writes_trajectories_meeting_the_constraint(tiny_checkpoint: Path, tmp_path: Path) -> None:
    out = tmp_path / "s"
    argv = [
        "prior",
        "sample",
        "--checkpoint",
        str(tiny_checkpoint),
        "--text",
        "a person punches with the right wrist",
        "--constraint",
        "right_wrist:30:0.5,-0.05,1.0",
        "--length-s",
        "3",
        "--num-samples",
        "2",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    summary = json.loads((out / "samples.json").read_text())
    assert len(summary["samples"]) == 2 and summary["filters"] == ["grounded", "joint_limits"]
    assert summary["num_accepted"] + summary["num_rejected"] == 2
    g = embodiment.g1()
    wrist = embodiment.FEATURE_KEYPOINT_NAMES.index("right_wrist")
    target = np.array([0.5, -0.05, 1.0])
    for i, s in enumerate(summary["samples"]):
        traj = RobotTrajectory.load(out / f"sample_{i:02d}.npz")
        assert traj.num_frames == 60 and traj.fps == 20.0
        assert ((traj.joint_pos >= g.pos_lower - 1e-9) & (traj.joint_pos <= g.pos_upper + 1e-9)).all()
        # the reported error is the robot's: MuJoCo FK of the written file gives the same number
        pos, _ = frame_poses(
            ("right_wrist_yaw_link",), traj.root_pos, traj.root_quat, traj.joint_pos, engine="mujoco"
        )
        robot = float(np.linalg.norm(pos[30, 0] - target))
        assert s["constraint_error_m"] == pytest.approx(robot, abs=1e-6)
        assert s["constraint_errors"][0]["frame"] == "right_wrist_yaw_link"
        assert robot < 0.05  # F_post puts the robot's wrist on the target
        with np.load(out / f"sample_{i:02d}_features.npz") as f:
            decoded = float(np.linalg.norm(f["keypoints"][30, wrist] - target))
        assert s["decoded_constraint_error_m"] == pytest.approx(decoded, abs=1e-5)
        assert s["kept"] is (not s["rejected_by"])


def test_constraint_syntax() -> None:
    assert parse_constraint("right_wrist:100:0.5,-0.05,1.0") == ("right_wrist", (100,), (0.5, -0.05, 1.0))
    assert parse_constraint("pelvis:3-5:0,0,0.7")[1] == (3, 4, 5)


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (["--constraint", "right_wrist:100"], "--constraint[0]"),
        (["--constraint", "nose:10:0,0,0"], "--constraint[0].keypoint"),
        (["--constraint", "pelvis:500:0,0,0"], "--constraint[0].frames"),
        (["--length-s", "2", "--constraint", "pelvis:50:0,0,0.7"], "--constraint[0].frames"),
        (["--num-samples", "17"], "--num-samples"),
        (["--num-samples", "3", "--max-draws", "2"], "--max-draws"),
        (["--filter", "vibes"], "--filter[0].name"),
        (["--filter", "target_error"], "--filter[0].name"),
        (["--constraint", "pelvis:5:0,nan,0"], "--constraint[0]"),
        (["--length-s", "11"], "--length-s"),
        (["--num-samples", "0"], "--num-samples"),
    ],
)
def test_bad_sample_arguments_exit_2_naming_the_field(
    tiny_checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], field: str
) -> None:
    argv = [
        "prior",
        "sample",
        "--checkpoint",
        str(tiny_checkpoint),
        "--text",
        "x",
        "--out",
        str(tmp_path),
        *extra,
    ]
    assert main(argv) == 2
    assert field in capsys.readouterr().err
