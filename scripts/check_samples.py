"""Check a ``dreamctl prior sample`` directory by MuJoCo forward kinematics of its trajectories.

Independent of what the command reported: every ``sample_XX.npz`` (RobotTrajectory) is read back
and measured with ``services.prior.tasks.geometry`` (``mj_kinematics`` on the G1 MJCF) —

* the error of each constraint (``KEYPOINT:FRAME[-FRAME]:X,Y,Z``, as ``prior sample`` takes it) on
  its G1 frame (``protos.embodiment.FEATURE_KEYPOINTS``, e.g. ``right_wrist_yaw_link``);
* the lowest sole point (heel/toe of either foot) per frame: its median, and the share of frames
  within ``--floor-tol`` m of the floor;
* the lowest ankle (``*_ankle_roll_link``) median height (a real G1 clip: 0.033-0.037 m);
* joint-limit violations (``protos.metrics.joint_limit_violations``).

Usage: ``PYTHONPATH=. python scripts/check_samples.py DIR --constraint right_wrist:100:0.5,-0.05,1.0``.
Prints one JSON line per sample, then a summary line (medians over samples).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from protos import embodiment as emb
from protos.metrics import joint_limit_violations
from protos.trajectory import RobotTrajectory
from services.common.kinematics.keypoints import frame_poses
from services.prior.cli import parse_constraint
from services.prior.tasks.geometry import FOOT_FRAMES, sole_points


def check(
    path: Path, constraints: list[tuple[str, tuple[int, ...], tuple[float, float, float]]], tol: float
) -> dict:
    """Measurements of one trajectory file (module doc)."""
    t = RobotTrajectory.load(path)
    frames = dict(emb.FEATURE_KEYPOINTS)
    errors = []
    for kp, fr, xyz in constraints:
        pos, _ = frame_poses((frames[kp],), t.root_pos, t.root_quat, t.joint_pos, engine="mujoco")
        d = np.linalg.norm(pos[list(fr), 0] - np.array(xyz), axis=-1)
        errors.append(
            {"keypoint": kp, "frame": frames[kp], "mean_m": float(d.mean()), "max_m": float(d.max())}
        )
    low = sole_points(t.root_pos, t.root_quat, t.joint_pos).reshape(t.num_frames, 4, 3)[..., 2].min(1)
    ankles, _ = frame_poses(FOOT_FRAMES, t.root_pos, t.root_quat, t.joint_pos, engine="mujoco")
    g = emb.g1()
    return {
        "file": path.name,
        "constraint_errors": errors,
        "lowest_sole_median_m": float(np.median(low)),
        "lowest_sole_min_m": float(low.min()),
        "grounded_share": float(np.mean(np.abs(low) <= tol)),
        "lowest_ankle_median_m": float(np.median(ankles[..., 2].min(1))),
        "joint_limit_violations": int(joint_limit_violations(t.joint_pos, g.pos_lower, g.pos_upper)),
    }


def main() -> None:
    """Check every ``sample_XX.npz`` of a directory (module doc)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--constraint", action="append", default=[], metavar="KEYPOINT:FRAME[-FRAME]:X,Y,Z")
    ap.add_argument("--floor-tol", type=float, default=0.02, help="grounded: |lowest sole| within this, m")
    args = ap.parse_args()
    cons = [parse_constraint(c, i) for i, c in enumerate(args.constraint)]
    rows = [check(p, cons, args.floor_tol) for p in sorted(args.dir.glob("sample_[0-9][0-9].npz"))]
    for r in rows:
        print(json.dumps(r))
    per = [[r["constraint_errors"][i]["mean_m"] for r in rows] for i in range(len(cons))]
    print(
        json.dumps(
            {
                "samples": len(rows),
                "median_constraint_error_m": [float(np.median(p)) for p in per],
                "max_constraint_error_m": [float(np.max(p)) for p in per],
                "min_grounded_share": min(r["grounded_share"] for r in rows),
                "lowest_ankle_median_m": [round(r["lowest_ankle_median_m"], 4) for r in rows],
                "joint_limit_violations": sum(r["joint_limit_violations"] for r in rows),
            }
        )
    )


if __name__ == "__main__":
    main()
