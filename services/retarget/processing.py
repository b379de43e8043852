"""A G1 trajectory → training windows: 20 fps, ≤ 10 s windows, start frame, 263-dim features, texts.

``process_trajectory`` resamples a retargeted (or converted g1) ``RobotTrajectory`` to the
prior's 20 fps, cuts it into windows of at most ``window_frames`` feature rows (a clip longer
than one window gives overlapping windows of full length, the last aligned to the clip's end; a
shorter clip gives one window of its true length — the prior pads with a mask), moves every
window to its own start frame (``motion_features.encode_trajectory`` + ``to_start_frame``),
encodes its features and re-times its texts to it.

A window of N feature rows keeps the N + 1 trajectory frames they were computed from, so
``encode_trajectory(window.trajectory).features == window.features`` (row t uses frames t, t + 1).

Fixed shapes: the FK behind the features compiles once per input length (~15 s on a 2-core CPU),
so windows are encoded padded to ``MAX_FRAMES + 1`` frames — the last frame repeated; rows before
the padding depend only on real frames — and FK runs in fixed chunks of ``FK_CHUNK_FRAMES``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from protos.api_retarget import ProcessingOptions
from protos.errors import InvalidInput
from protos.human import HumanClip, TextSpan
from protos.motion import FEATURE_FPS, MAX_FRAMES
from protos.trajectory import RobotTrajectory
from services.common.motion_features import encode_trajectory, smpl22_positions, to_start_frame

__all__ = [
    "ENCODE_FRAMES",
    "FK_CHUNK_FRAMES",
    "Window",
    "encode_window",
    "feature_rows",
    "process_trajectory",
    "retime_texts",
    "slice_trajectory",
    "source_frames",
    "trajectory_texts",
    "window_starts",
]

ENCODE_FRAMES = MAX_FRAMES + 1
"""Frames every window is padded to before encoding (one FK compilation for all windows)."""

FK_CHUNK_FRAMES = 256
"""Frames per FK call (``frame_poses(..., chunk=FK_CHUNK_FRAMES)``: one compilation per frame set)."""


@dataclass(frozen=True)
class Window:
    """One training window of a clip.

    Attributes:
        clip_id: Id of the clip it comes from (``<source id>/<clip name>``).
        index: Position among the clip's windows, from 0.
        start_frame: First frame in the clip at 20 fps.
        features: (N, 263) float32 features, N ≤ ``window_frames``.
        trajectory: N + 1 frames at 20 fps in the window's start frame.
        texts: Texts re-timed to the window (start at 0 s).
        source_keypoints: (N + 1, 22, 3) the source human's SMPL-22 joints aligned with
            ``trajectory``, at human scale, in the window's start frame divided by
            ``retarget_scale`` (``protos.robot_dataset``); None for robot-native sources.
        retarget_scale: Human → robot length scale of the clip, or None.
    """

    clip_id: str
    index: int
    start_frame: int
    features: np.ndarray
    trajectory: RobotTrajectory
    texts: tuple[TextSpan, ...]
    source_keypoints: np.ndarray | None = None
    retarget_scale: float | None = None

    @property
    def window_id(self) -> str:
        """``<clip id>#<index>``, unique in a dataset."""
        return f"{self.clip_id}#{self.index:03d}"

    @property
    def length(self) -> int:
        """Feature rows N."""
        return int(self.features.shape[0])


def slice_trajectory(traj: RobotTrajectory, start: int, stop: int, **changes: Any) -> RobotTrajectory:
    """Frames ``[start, stop)`` of a trajectory (optional arrays sliced too); ``changes`` replace fields."""
    sl = slice(start, stop)
    fields: dict[str, Any] = {
        "fps": traj.fps,
        "root_pos": traj.root_pos[sl],
        "root_quat": traj.root_quat[sl],
        "joint_pos": traj.joint_pos[sl],
        "hand_state": None if traj.hand_state is None else traj.hand_state[sl],
        "object_pose": None if traj.object_pose is None else traj.object_pose[sl],
        "text": traj.text,
        "source": traj.source,
        "meta": traj.meta,
    }
    return RobotTrajectory(**(fields | changes))


def encode_window(traj: RobotTrajectory) -> tuple[np.ndarray, float, np.ndarray]:
    """Features of a 20 fps trajectory of 2..``ENCODE_FRAMES`` frames, encoded at a fixed padded shape.

    Returns:
        ``(features (T - 1, 263) float32, start yaw (rad), start origin (3,))`` exactly as
        ``encode_trajectory(traj)`` gives them.
    """
    T = traj.num_frames
    if not 2 <= T <= ENCODE_FRAMES:
        raise InvalidInput("trajectory", f"window of {T} frames; expected 2..{ENCODE_FRAMES}")
    idx = np.minimum(np.arange(ENCODE_FRAMES), T - 1)
    padded = RobotTrajectory(
        fps=traj.fps,
        root_pos=traj.root_pos[idx],
        root_quat=traj.root_quat[idx],
        joint_pos=traj.joint_pos[idx],
    )
    enc = encode_trajectory(padded, fps=traj.fps)
    return enc.features[: T - 1], enc.start_yaw, enc.start_origin


def feature_rows(duration_s: float) -> int:
    """Feature rows of a clip lasting ``duration_s`` seconds once resampled to 20 fps (frames − 1)."""
    return math.floor(duration_s * FEATURE_FPS + 1e-9)


def window_starts(frames: int, window_frames: int, overlap_frames: int) -> list[int]:
    """First frames of the windows of a clip of ``frames`` frames (each window spans ``window_frames + 1``).

    A clip that fits gives ``[0]``; a longer one gives starts ``stride = window_frames −
    overlap_frames`` apart, plus a last window ending on the clip's last frame.
    """
    span = window_frames + 1
    if frames <= span:
        return [0]
    stride = window_frames - overlap_frames
    starts = list(range(0, frames - span + 1, stride))
    if starts[-1] != frames - span:
        starts.append(frames - span)
    return starts


def trajectory_texts(traj: RobotTrajectory) -> tuple[TextSpan, ...]:
    """Texts of a trajectory: ``meta["texts"]`` (as the retargeter writes them), else ``text``."""
    items = traj.meta.get("texts") if isinstance(traj.meta, Mapping) else None
    if isinstance(items, list) and items:
        spans = []
        for item in items:
            if isinstance(item, Mapping) and isinstance(item.get("text"), str):
                spans.append(TextSpan(item["text"], float(item.get("start_s") or 0.0), item.get("end_s")))
        return tuple(spans)
    return (TextSpan(traj.text),) if traj.text.strip() else ()


def retime_texts(
    texts: Sequence[TextSpan], start_s: float, end_s: float, clip_end_s: float, min_overlap: float
) -> tuple[TextSpan, ...]:
    """Texts of a clip that belong to the window ``[start_s, end_s]``, re-timed to start at 0.

    Whole-clip texts always belong. A timed span belongs when at least ``min_overlap`` of its
    length or of the window's lies inside; it is clipped to the window (an end at or after the
    window's end becomes None, "to the end").
    """
    out: list[TextSpan] = []
    length = end_s - start_s
    for span in texts:
        s, e = span.start_s, clip_end_s if span.end_s is None else span.end_s
        if s <= 0.0 and span.end_s is None:
            out.append(TextSpan(span.text))
            continue
        inside = min(e, end_s) - max(s, start_s)
        if inside <= 0.0:
            continue
        if inside < min_overlap * max(e - s, 1e-9) and inside < min_overlap * max(length, 1e-9):
            continue
        new_start = max(s, start_s) - start_s
        new_end = None if e >= end_s - 1e-9 else e - start_s
        out.append(TextSpan(span.text, round(new_start, 6), None if new_end is None else round(new_end, 6)))
    return tuple(out)


def source_frames(source: HumanClip, frames: int) -> np.ndarray | None:
    """The source's SMPL-22 joints at 20 fps, ``frames`` long (world frame, human scale), or None.

    The retargeted trajectory and its source span the same time from t = 0, so frame k of both at
    20 fps is time k / 20; a last frame lost to rounding is repeated. None when the source lacks
    SMPL joints that cannot be filled (``motion_features.smpl22_positions``).
    """
    clip = source.resample(FEATURE_FPS) if not math.isclose(source.fps, FEATURE_FPS) else source
    pos = smpl22_positions(clip.joint_names, clip.positions)
    if pos is None:
        return None
    idx = np.minimum(np.arange(frames), clip.num_frames - 1)
    return pos[idx]


def _source_window(
    human: np.ndarray, start: int, stop: int, yaw: float, origin: np.ndarray, scale: float
) -> np.ndarray:
    """Human joints of frames ``[start, stop)`` moved with the robot window's start frame, ÷ scale."""
    c, s = np.cos(-yaw), np.sin(-yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return ((human[start:stop] - origin / scale) @ R.T).astype(np.float32)


def process_trajectory(
    traj: RobotTrajectory,
    clip_id: str,
    options: ProcessingOptions | None = None,
    texts: Sequence[TextSpan] | None = None,
    source: HumanClip | None = None,
) -> list[Window]:
    """Cut a trajectory into canonicalised, encoded training windows (module doc).

    Args:
        traj: The clip, any frame rate, world frame.
        clip_id: Id given to the windows (``<source id>/<clip name>``).
        options: Windowing; defaults to ``ProcessingOptions()``.
        texts: The clip's texts; default ``trajectory_texts(traj)``.
        source: The human clip ``traj`` was retargeted from (its scale is
            ``traj.meta["retarget_scale"]``); its SMPL-22 joints are kept per window.

    Returns:
        The windows in time order.

    Raises:
        InvalidInput: The clip has fewer than ``options.min_frames`` feature rows at 20 fps
            (field ``too_short``), or a window encodes to non-finite features.
    """
    options = options or ProcessingOptions()
    spans = trajectory_texts(traj) if texts is None else tuple(texts)
    rows = feature_rows(traj.duration_s)
    if rows < options.min_frames:
        raise InvalidInput(
            "too_short",
            f"{clip_id}: {rows} feature rows at {FEATURE_FPS:g} fps ({traj.duration_s:.2f} s), "
            f"need at least {options.min_frames}",
        )
    clip = traj.resample(FEATURE_FPS) if not math.isclose(traj.fps, FEATURE_FPS) else traj
    human = source_frames(source, clip.num_frames) if source is not None else None
    scale = float(traj.meta.get("retarget_scale", 0.0)) if isinstance(traj.meta, Mapping) else 0.0
    if not scale > 0:
        human = None
    windows = []
    for k, start in enumerate(window_starts(clip.num_frames, options.window_frames, options.overlap_frames)):
        stop = min(clip.num_frames, start + options.window_frames + 1)
        t0, t1 = start / FEATURE_FPS, (stop - 1) / FEATURE_FPS
        spans_k = retime_texts(spans, t0, t1, clip.duration_s, options.text_min_overlap)
        meta = {
            **traj.meta,
            "clip_id": clip_id,
            "window": k,
            "start_s": t0,
            "texts": [s.__dict__ for s in spans_k],
        }
        piece = slice_trajectory(clip, start, stop, text=spans_k[0].text if spans_k else "", meta=meta)
        features, yaw, origin = encode_window(piece)
        if not np.isfinite(features).all():
            raise InvalidInput("features", f"{clip_id} window {k}: non-finite features")
        src = None if human is None else _source_window(human, start, stop, yaw, origin, scale)
        windows.append(
            Window(
                clip_id,
                k,
                start,
                features,
                to_start_frame(piece, yaw, origin),
                spans_k,
                src,
                scale if src is not None else None,
            )
        )
    return windows
