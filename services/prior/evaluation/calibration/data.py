"""The human-space side of the prompt-calibration baseline: the data and the human model.

The source keypoints of a robot-space dataset as human features, and the prior's own model and
training loop trained on them. Part of ``services.prior.evaluation.calibration`` (its package
doc describes the experiment).
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protos import embodiment as emb
from protos.errors import InvalidInput
from protos.human import REQUIRED_HUMAN_JOINTS
from protos.motion import feature_statistics
from services.common.motion_features import encode_human_features
from services.prior.training.data import MotionClip

__all__ = ["HUMAN_META", "HumanData", "load_human_data", "read_human_meta", "train_human_model"]

log = logging.getLogger(__name__)


HUMAN_META = "human_space.json"
"""File in a human-space checkpoint directory: what it was trained on and its retarget scale."""


_HUMAN_IDX = [emb.FEATURE_KEYPOINT_NAMES.index(n) for n in REQUIRED_HUMAN_JOINTS]


_FEATURE_FRAMES = tuple(f for _, f in emb.FEATURE_KEYPOINTS)


@dataclass(frozen=True)
class HumanData:
    """Human-space training data of a robot-space dataset.

    Attributes:
        clips: Human features (``encode_human_features``) and captions of every window with a source.
        mean: (263,) feature mean.
        std: (263,) feature std (per-group averaged, ``protos.motion.feature_statistics``).
        retarget_scale: Median human → robot length scale of those windows.
    """

    clips: list[MotionClip]
    mean: np.ndarray
    std: np.ndarray
    retarget_scale: float

    @property
    def subject_height_m(self) -> float:
        """The training subjects' height implied by the scale: robot height / scale."""
        return emb.ROBOT_HEIGHT_M / self.retarget_scale


def load_human_data(dataset: Path, split: str | None = "train") -> HumanData:
    """Human features of a dataset's windows that have source keypoints.

    Raises:
        InvalidInput: No dataset there, or none of its windows has source keypoints (field ``--dataset``).
    """
    from protos.robot_dataset import RobotSpaceDataset

    if not (Path(dataset) / "manifest.json").is_file():
        raise InvalidInput("--dataset", f"{dataset} is not a robot-space dataset (no manifest.json)")
    clips, scales = [], []
    for s in RobotSpaceDataset(dataset, split=split):
        if s.source_keypoints is None or s.retarget_scale is None:
            continue
        feats = encode_human_features(s.source_keypoints[: s.length + 1])
        clips.append(MotionClip(feats, tuple(dict.fromkeys(t.text for t in s.texts if t.text))))
        scales.append(s.retarget_scale)
    if not clips:
        raise InvalidInput(
            "--dataset", f"{dataset} has no {split or 'any'} windows with source keypoints (rebuild it)"
        )
    mean, std = feature_statistics([c.features for c in clips])
    return HumanData(clips, mean, std, float(np.median(scales)))


def train_human_model(
    data: HumanData, out: Path, config: Any, dataset: Path | None = None, progress: bool = True
) -> Path:
    """Train the prior's model on human features (``services.prior.training.loop.train`` unchanged).

    Args:
        data: ``load_human_data``'s result.
        out: Checkpoint directory (resumed if present).
        config: A ``services.prior.training.loop.TrainConfig``.
        dataset: Recorded in ``human_space.json``.
        progress: Show a progress bar.

    Returns:
        ``out``, with ``human_space.json`` written.
    """
    from services.prior.training.loop import train

    out = Path(out)
    train(out, {"human": data.clips}, {"human": 1.0}, data.mean, data.std, config, progress=progress)
    meta = {
        "space": "human",
        "dataset": str(dataset) if dataset is not None else None,
        "windows": len(data.clips),
        "retarget_scale": data.retarget_scale,
        "subject_height_m": data.subject_height_m,
        "train": asdict(config),
    }
    (out / HUMAN_META).write_text(json.dumps(meta, indent=2))
    return out


def read_human_meta(checkpoint: Path) -> dict[str, Any]:
    """``human_space.json`` of a human-space checkpoint.

    Raises:
        InvalidInput: Not a human-space checkpoint (field ``--human-checkpoint``).
    """
    path = Path(checkpoint) / HUMAN_META
    if not (Path(checkpoint) / "config.json").is_file() or not path.is_file():
        raise InvalidInput(
            "--human-checkpoint", f"{checkpoint} is not a human-space checkpoint (no {HUMAN_META})"
        )
    meta: dict[str, Any] = json.loads(path.read_text())
    return meta
