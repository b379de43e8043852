"""Writing window packs (shards, item results); their layout and reader live in ``protos.robot_dataset``."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from protos.human import HUMAN_JOINT_NAMES
from protos.motion import FEATURE_DIM, FEATURE_FPS
from protos.robot_dataset import PACK_SCHEMA, WindowPack, read_pack, read_pack_meta, texts_json
from services.retarget.processing import Window

__all__ = ["PACK_SCHEMA", "WindowPack", "read_pack", "read_pack_meta", "window_from_pack", "write_pack"]

_TRAJ_KEYS = ("root_pos", "root_quat", "joint_pos", "object_pose")


def _str_array(values: Sequence[str]) -> np.ndarray:
    return np.array(list(values), dtype=str) if len(values) else np.zeros(0, dtype="<U1")


def _source_columns(windows: Sequence[Window]) -> dict[str, np.ndarray]:
    """The optional source-human columns (``protos.robot_dataset``): keypoints, flags, scales."""
    J = len(HUMAN_JOINT_NAMES)
    kps = [
        w.source_keypoints if w.source_keypoints is not None else np.zeros((w.length + 1, J, 3))
        for w in windows
    ]
    return {
        "source_keypoints": (np.concatenate(kps) if kps else np.zeros((0, J, 3))).astype(np.float32),
        "has_source": np.array([w.source_keypoints is not None for w in windows], dtype=bool),
        "retarget_scale": np.array(
            [
                w.retarget_scale if w.source_keypoints is not None and w.retarget_scale else 0.0
                for w in windows
            ],
            dtype=np.float32,
        ),
    }


def write_pack(
    path: Path,
    windows: Sequence[Window],
    source_ids: Sequence[str],
    weights: Sequence[float],
    splits: Sequence[str] | None = None,
    meta: Mapping[str, Any] | None = None,
) -> Path:
    """Write windows as one pack, atomically (temporary file, fsync, rename).

    Args:
        path: Destination ``.npz``.
        windows: The windows, in the order to store them.
        source_ids: (W,) source id of each window.
        weights: (W,) sampling weight of each window.
        splits: (W,) split of each window, or None (all "").
        meta: JSON object stored under ``meta``.

    Returns:
        ``path``.
    """
    W = len(windows)
    if len(source_ids) != W or len(weights) != W or (splits is not None and len(splits) != W):
        raise ValueError("source_ids, weights and splits need one entry per window")
    lengths = np.array([w.length for w in windows], dtype=np.int64)
    frames = lengths + 1
    empty = {"root_pos": 3, "root_quat": 4, "joint_pos": 29, "object_pose": 7}
    traj: dict[str, list[np.ndarray]] = {k: [] for k in _TRAJ_KEYS}
    for w in windows:
        t = w.trajectory
        traj["root_pos"].append(t.root_pos)
        traj["root_quat"].append(t.root_quat)
        traj["joint_pos"].append(t.joint_pos)
        traj["object_pose"].append(
            t.object_pose if t.object_pose is not None else np.zeros((t.num_frames, 7))
        )
    arrays: dict[str, np.ndarray] = {
        "schema": np.array(PACK_SCHEMA),
        "fps": np.array(FEATURE_FPS, dtype=np.float64),
        "window_ids": _str_array([w.window_id for w in windows]),
        "clip_ids": _str_array([w.clip_id for w in windows]),
        "source_ids": _str_array(list(source_ids)),
        "window_index": np.array([w.index for w in windows], dtype=np.int32),
        "start_frame": np.array([w.start_frame for w in windows], dtype=np.int32),
        "feature_offsets": np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64) if W else lengths,
        "lengths": lengths,
        "features": (
            np.concatenate([w.features for w in windows]).astype(np.float32)
            if W
            else np.zeros((0, FEATURE_DIM), np.float32)
        ),
        "frame_offsets": np.concatenate([[0], np.cumsum(frames)[:-1]]).astype(np.int64) if W else frames,
        "frame_lengths": frames,
        "has_object": np.array([w.trajectory.object_pose is not None for w in windows], dtype=bool),
        "texts": _str_array([texts_json(w.texts) for w in windows]),
        "weights": np.array(list(weights), dtype=np.float32),
        "splits": _str_array(list(splits) if splits is not None else [""] * W),
        "meta": np.array(json.dumps(dict(meta or {}), sort_keys=True, allow_nan=False)),
    }
    for key in _TRAJ_KEYS:
        arrays[key] = (np.concatenate(traj[key]) if W else np.zeros((0, empty[key]))).astype(np.float32)
    arrays |= _source_columns(windows)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def window_from_pack(pack: WindowPack, i: int) -> Window:
    """Window ``i`` of a pack as ``processing.Window``."""
    return Window(
        clip_id=str(pack.arrays["clip_ids"][i]),
        index=int(pack.arrays["window_index"][i]),
        start_frame=int(pack.arrays["start_frame"][i]),
        features=pack.features(i),
        trajectory=pack.trajectory(i),
        texts=pack.texts(i),
        source_keypoints=pack.source_keypoints(i),
        retarget_scale=pack.retarget_scale(i),
    )
