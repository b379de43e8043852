"""``dreamctl motion …``: encode RobotTrajectory files into features, compute dataset statistics."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from protos.errors import InvalidInput

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``motion`` command group."""
    p = sub.add_parser("motion", help="robot-space motion representation (263-dim features)")
    msub = p.add_subparsers(dest="motion_command", metavar="SUBCOMMAND", required=True)

    enc = msub.add_parser("encode", help="RobotTrajectory .npz -> features + decoded keypoints .npz")
    enc.add_argument("input", type=Path, help="RobotTrajectory file (schema dreamctl.robot_trajectory/1)")
    enc.add_argument("--out", type=Path, required=True, help="output .npz")
    enc.set_defaults(func=_encode)

    st = msub.add_parser("stats", help="mean/std over feature or RobotTrajectory files (HumanML3D rule)")
    st.add_argument(
        "inputs", type=Path, nargs="+", help="files written by `motion encode` or RobotTrajectory files"
    )
    st.add_argument("--out", type=Path, required=True, help="output .npz with mean (263,) and std (263,)")
    st.set_defaults(func=_stats)


def _encode(args: argparse.Namespace) -> int:
    from protos import embodiment
    from protos.trajectory import RobotTrajectory
    from services.common.motion_features import encode_trajectory

    clip = encode_trajectory(RobotTrajectory.load(args.input))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        args.out,
        features=clip.features,
        keypoints=clip.keypoints,
        keypoint_names=np.array(embodiment.FEATURE_KEYPOINT_NAMES),
        keypoint_frames=np.array([f for _, f in embodiment.FEATURE_KEYPOINTS]),
        fps=np.float64(20.0),
        start_yaw=np.float64(clip.start_yaw),
        start_origin=clip.start_origin,
    )
    print(f"wrote {args.out}: features {clip.features.shape}, keypoints {clip.keypoints.shape}")
    return 0


def _load_features(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InvalidInput("inputs", f"{path} is not a file")
    with np.load(path, allow_pickle=False) as npz:
        if "features" in npz.files:
            return np.asarray(npz["features"])
        if "schema" in npz.files:
            from protos.trajectory import RobotTrajectory
            from services.common.motion_features import encode_trajectory

            return encode_trajectory(RobotTrajectory.load(path)).features
    raise InvalidInput("inputs", f"{path} has neither `features` nor a RobotTrajectory schema")


def _stats(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from protos.motion import feature_statistics

    feats = [_load_features(p) for p in tqdm(args.inputs, desc="encoding", unit="file")]
    mean, std = feature_statistics(feats)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(args.out, mean=mean, std=std, frames=np.int64(sum(len(f) for f in feats)))
    print(f"wrote {args.out}: {len(feats)} clips, {sum(len(f) for f in feats)} frames")
    return 0
