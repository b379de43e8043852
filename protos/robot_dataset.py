"""Robot-space datasets on disk: window packs and the dataset reader (written by retarget, read by the prior).

Window packs: many training windows in one ``.npz`` (no pickle), for shards and item results.

Schema ``dreamctl.robot_space_windows/1``; W windows, window w has ``lengths[w]`` = N_w feature
rows and ``frame_lengths[w]`` = N_w + 1 trajectory frames, stored back to back:

=================== =============== ====================================================
key                 shape, dtype    content
=================== =============== ====================================================
``schema``          (), str         ``dreamctl.robot_space_windows/1``
``fps``             (), float64     20 (features and trajectories)
``window_ids``      (W,), str       ``<clip id>#<k>``
``clip_ids``        (W,), str       ``<source id>/<clip name>``
``source_ids``      (W,), str       ``<format>:<path relative to its data root>``
``window_index``    (W,), int32     k, the window's position in its clip
``start_frame``     (W,), int32     first frame in the 20 fps clip
``feature_offsets`` (W,), int64     first row of window w in ``features``
``lengths``         (W,), int64     N_w
``features``        (ΣN, 263) f32   263-dim features (``protos.motion``)
``frame_offsets``   (W,), int64     first row of window w in the trajectory arrays
``frame_lengths``   (W,), int64     N_w + 1
``root_pos``        (ΣF, 3) f32     pelvis position, start frame of the window, m
``root_quat``       (ΣF, 4) f32     pelvis orientation, w x y z
``joint_pos``       (ΣF, 29) f32    joint angles, rad, ``embodiment.JOINT_NAMES`` order
``object_pose``     (ΣF, 7) f32     object xyz + quaternion (start frame); zeros if absent
``has_object``      (W,), bool      whether window w has an object pose
``texts``           (W,), str       JSON list of ``{"text", "start_s", "end_s"}`` per window
``weights``         (W,), f32       sampling weight of the window's source
``splits``          (W,), str       ``train`` / ``val`` / ``test`` ("" in item results)
``meta``            (), str         JSON object (item results: what produced them)
=================== =============== ====================================================

Optional columns (packs written before them still read; every window then has no source):

==================== =============== ===================================================
key                  shape, dtype    content
==================== =============== ===================================================
``source_keypoints`` (ΣF, 22, 3) f32 the source human's SMPL-22 joints
                                     (``protos.human.HUMAN_JOINT_NAMES``) at the human's own
                                     scale, aligned frame-for-frame with the robot frames,
                                     in the window's start frame divided by the retarget
                                     scale: ``source_keypoints × retarget_scale`` ≈ the
                                     robot keypoints; zeros where ``has_source`` is False
``has_source``       (W,), bool      whether window w has source keypoints (False for
                                     robot-native ``g1`` sources)
``retarget_scale``   (W,), f32       human → robot length scale of the retargeting (0
                                     without a source)
==================== =============== ===================================================
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protos.errors import InvalidInput
from protos.human import TextSpan
from protos.trajectory import RobotTrajectory

__all__ = [
    "DATASET_SCHEMA",
    "PACK_SCHEMA",
    "SPLITS",
    "RobotSpaceDataset",
    "RobotSpaceSample",
    "WindowPack",
    "read_pack",
    "read_pack_meta",
    "texts_json",
]

PACK_SCHEMA = "dreamctl.robot_space_windows/1"
"""Schema string of a window pack."""

DATASET_SCHEMA = "dreamctl.robot_space_dataset/1"
"""Schema of a dataset's ``manifest.json``."""

SPLITS = ("train", "val", "test")
"""Split names, in order."""


def texts_json(texts: Sequence[TextSpan]) -> str:
    """Texts as the JSON string stored per window."""
    return json.dumps([{"text": t.text, "start_s": t.start_s, "end_s": t.end_s} for t in texts])


@dataclass(frozen=True)
class WindowPack:
    """A pack read into memory (``read_pack``); ``window(i)`` rebuilds one window."""

    arrays: dict[str, np.ndarray]
    """Every key of the file (module doc)."""
    meta: dict[str, Any]
    """The decoded ``meta`` object."""

    def __len__(self) -> int:
        return int(self.arrays["lengths"].shape[0])

    def features(self, i: int) -> np.ndarray:
        """(N_i, 263) features of window ``i``."""
        a = int(self.arrays["feature_offsets"][i])
        return self.arrays["features"][a : a + int(self.arrays["lengths"][i])]

    def has_source(self, i: int) -> bool:
        """Whether window ``i`` has source human keypoints (False for packs without the columns)."""
        return "has_source" in self.arrays and bool(self.arrays["has_source"][i])

    def source_keypoints(self, i: int) -> np.ndarray | None:
        """(N_i + 1, 22, 3) source human joints of window ``i`` (module doc), or None."""
        if not self.has_source(i):
            return None
        a = int(self.arrays["frame_offsets"][i])
        return self.arrays["source_keypoints"][a : a + int(self.arrays["frame_lengths"][i])]

    def retarget_scale(self, i: int) -> float | None:
        """Human → robot scale of window ``i``, or None without a source."""
        return float(self.arrays["retarget_scale"][i]) if self.has_source(i) else None

    def texts(self, i: int) -> tuple[TextSpan, ...]:
        """Texts of window ``i``."""
        return tuple(
            TextSpan(t["text"], t["start_s"], t["end_s"]) for t in json.loads(str(self.arrays["texts"][i]))
        )

    def trajectory(self, i: int) -> RobotTrajectory:
        """The N_i + 1 frames of window ``i`` as a RobotTrajectory (start frame, 20 fps)."""
        a = int(self.arrays["frame_offsets"][i])
        sl = slice(a, a + int(self.arrays["frame_lengths"][i]))
        texts = self.texts(i)
        return RobotTrajectory(
            fps=float(self.arrays["fps"]),
            root_pos=self.arrays["root_pos"][sl],
            root_quat=self.arrays["root_quat"][sl],
            joint_pos=self.arrays["joint_pos"][sl],
            object_pose=self.arrays["object_pose"][sl] if bool(self.arrays["has_object"][i]) else None,
            text=texts[0].text if texts else "",
            source=str(self.arrays["source_ids"][i]),
            meta={
                "window_id": str(self.arrays["window_ids"][i]),
                "clip_id": str(self.arrays["clip_ids"][i]),
                "start_frame": int(self.arrays["start_frame"][i]),
                "texts": [t.__dict__ for t in texts],
            },
        )


def read_pack(path: Path) -> WindowPack:
    """Read a window pack (``allow_pickle=False``).

    Raises:
        InvalidInput: Not a readable pack of this schema (field ``path``).
    """
    try:
        with np.load(Path(path), allow_pickle=False) as npz:
            arrays = {k: np.asarray(npz[k]) for k in npz.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InvalidInput("path", f"{path} is not a readable window pack ({exc})") from None
    if str(arrays.get("schema", "")) != PACK_SCHEMA:
        raise InvalidInput("path", f"{path}: schema {arrays.get('schema')!r}, expected {PACK_SCHEMA}")
    return WindowPack(arrays, json.loads(str(arrays["meta"])))


def read_pack_meta(path: Path) -> dict[str, Any]:
    """Only the ``meta`` object of a pack (reads nothing else).

    Raises:
        InvalidInput: Not a readable pack of this schema (field ``path``).
    """
    try:
        with np.load(Path(path), allow_pickle=False) as npz:
            schema, meta = str(npz["schema"]), str(npz["meta"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as exc:
        raise InvalidInput("path", f"{path} is not a readable window pack ({exc})") from None
    if schema != PACK_SCHEMA:
        raise InvalidInput("path", f"{path}: schema {schema!r}, expected {PACK_SCHEMA}")
    return json.loads(meta)  # type: ignore[no-any-return]


@dataclass(frozen=True)
class RobotSpaceSample:
    """One window of a robot-space dataset.

    Attributes:
        features: (N, 263) float32 raw (unnormalised) features at 20 fps.
        length: N, the number of valid rows (≤ 200; the trainer pads and masks).
        texts: Texts re-timed to the window.
        trajectory: The N + 1 frames the features come from (20 fps, the window's start frame).
        window_id: ``<clip id>#<k>``.
        clip_id: ``<source id>/<clip name>``.
        source_id: ``<format>:<relative path>``.
        split: ``train``, ``val`` or ``test``.
        weight: Sampling weight of the window's source.
        source_keypoints: (N + 1, 22, 3) float32 source human joints aligned with ``trajectory``
            (module doc: human scale, start frame / retarget scale), or None (robot-native source,
            or a pack written before the column existed).
        retarget_scale: Human → robot length scale, or None without a source.
    """

    features: np.ndarray
    length: int
    texts: tuple[TextSpan, ...]
    trajectory: RobotTrajectory
    window_id: str
    clip_id: str
    source_id: str
    split: str
    weight: float
    source_keypoints: np.ndarray | None = None
    retarget_scale: float | None = None


class RobotSpaceDataset:
    """Reads a finished dataset directory (every shard is loaded into memory, ``allow_pickle=False``).

    Args:
        path: The dataset directory (``<home>/datasets/<id>``).
        split: Only this split's windows (``train``, ``val``, ``test``), or None for all.
    """

    def __init__(self, path: str | Path, split: str | None = None) -> None:
        self.path = Path(path)
        """The dataset directory."""
        if split is not None and split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        self.manifest: dict[str, Any] = json.loads((self.path / "manifest.json").read_text())
        """The decoded ``manifest.json``."""
        if self.manifest.get("schema") != DATASET_SCHEMA:
            raise ValueError(
                f"{self.path}: schema {self.manifest.get('schema')!r}, expected {DATASET_SCHEMA}"
            )
        with np.load(self.path / "stats.npz", allow_pickle=False) as stats:
            self.mean: np.ndarray = np.asarray(stats["mean"])
            """(263,) feature mean (``stats.npz``)."""
            self.std: np.ndarray = np.asarray(stats["std"])
            """(263,) feature std, per-group averaged (``stats.npz``)."""
        self._packs: list[WindowPack] = [read_pack(self.path / s["path"]) for s in self.manifest["shards"]]
        self._index = [
            (k, i)
            for k, pack in enumerate(self._packs)
            for i in range(len(pack))
            if split is None or str(pack.arrays["splits"][i]) == split
        ]

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i: int) -> RobotSpaceSample:
        if not -len(self) <= i < len(self):
            raise IndexError(f"window {i} of {len(self)}")
        k, j = self._index[i]
        pack = self._packs[k]
        a = pack.arrays
        return RobotSpaceSample(
            features=pack.features(j),
            length=int(a["lengths"][j]),
            texts=pack.texts(j),
            trajectory=pack.trajectory(j),
            window_id=str(a["window_ids"][j]),
            clip_id=str(a["clip_ids"][j]),
            source_id=str(a["source_ids"][j]),
            split=str(a["splits"][j]),
            weight=float(a["weights"][j]),
            source_keypoints=pack.source_keypoints(j),
            retarget_scale=pack.retarget_scale(j),
        )

    def __iter__(self) -> Iterator[RobotSpaceSample]:
        for i in range(len(self)):
            yield self[i]

    @property
    def lengths(self) -> np.ndarray:
        """(len,) feature rows of every window, in order (for length-bucketed sampling)."""
        return np.array([int(self._packs[k].arrays["lengths"][j]) for k, j in self._index], dtype=np.int64)
