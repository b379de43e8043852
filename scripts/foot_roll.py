"""How flat the grounded feet of robot motions are, by MuJoCo forward kinematics.

The roll of a foot is the tilt of its sole's lateral axis (the ``*_ankle_roll_link`` frame's y axis,
level with the sole at the default pose) out of the horizontal plane: ``asin(R[2, 1])``. Frames on
which that link is below ``--height`` m count as grounded (a flat sole puts it at 0.037 m). A
robot standing on the soles of its feet holds this near zero; a reference whose feet are rolled
onto their edges asks the ankle roll for its limit (docs/benchmarks.md).

Inputs: ``RobotTrajectory`` ``.npz`` files, directories of them (a batch's ``trajectories/``, a
``prior sample`` directory), G1-native whole-body-tracking ``.npz`` clips, or a dataset shard
(``shards/shard_*.npz``: every window of the shard).

Usage: ``PYTHONPATH=. python scripts/foot_roll.py PATH [PATH ...] [--height 0.08]``.
Prints one JSON line per input: the grounded-frame |roll| median, p90 and share above 5° over both
feet, and the share of frames the soft-limit box holds an ankle roll on its bound.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from protos import embodiment as emb
from services.common.kinematics.keypoints import frame_poses
from services.prior.tasks.geometry import FOOT_FRAMES


def _motions(path: Path) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(root_pos, root_quat, joint_pos) of every motion in ``path`` (module doc)."""
    from services.trainer.references import load_trajectories

    if path.is_file() and path.name.startswith("shard_"):
        z = np.load(path, allow_pickle=False)
        out = []
        for o, n in zip(z["frame_offsets"], z["frame_lengths"], strict=True):
            s = slice(int(o), int(o + n))
            out.append((z["root_pos"][s], z["root_quat"][s], z["joint_pos"][s]))
        return out
    return [(t.root_pos, t.root_quat, t.joint_pos) for t in load_trajectories(path)]


def foot_roll(
    root_pos: np.ndarray, root_quat: np.ndarray, joint_pos: np.ndarray, height: float
) -> np.ndarray:
    """|roll| in degrees of each grounded foot-frame of one motion, flattened."""
    pos, rot = frame_poses(FOOT_FRAMES, root_pos, root_quat, joint_pos, engine="mujoco")
    roll = np.degrees(np.abs(np.arcsin(np.clip(rot[..., 2, 1], -1.0, 1.0))))  # (T, 2)
    return roll[pos[..., 2] < height]


def main() -> None:
    """Print the measurements of every input (module doc)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", type=Path)
    ap.add_argument("--height", type=float, default=0.08, help="grounded: ankle-roll link below this, m")
    args = ap.parse_args()
    lo, hi = emb.g1().soft_bounds()
    names = list(emb.JOINT_NAMES)
    rolls = [names.index("left_ankle_roll_joint"), names.index("right_ankle_roll_joint")]
    for path in args.paths:
        motions = _motions(path)
        r = np.concatenate([foot_roll(*m, args.height) for m in motions])
        q = np.concatenate([m[2] for m in motions])[:, rolls]
        on = (q <= lo[rolls] + 1e-3) | (q >= hi[rolls] - 1e-3)
        print(
            json.dumps(
                {
                    "path": str(path),
                    "motions": len(motions),
                    "grounded_foot_frames": int(r.size),
                    "roll_median_deg": round(float(np.median(r)), 2) if r.size else None,
                    "roll_p90_deg": round(float(np.percentile(r, 90)), 2) if r.size else None,
                    "share_over_5deg": round(float(np.mean(r > 5.0)), 3) if r.size else None,
                    "ankle_roll_on_soft_bound_share": [round(float(x), 3) for x in on.mean(0)],
                }
            )
        )


if __name__ == "__main__":
    main()
