"""Prior test fixtures: real robot-space features from the demo G1 clips."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from protos.motion import feature_statistics
from protos.trajectory_formats import from_mjlab_npz
from services.common.motion_features import encode_trajectory
from services.prior.training.data import MotionClip
from services.prior.training.loop import TRAIN_PRESETS, train


@pytest.fixture(scope="session")
def feature_clips(demo_dir: Path) -> list[MotionClip]:
    """Windows of 120 frames (stride 40) of the three demo G1 clips, with a caption each."""
    clips = []
    for path in sorted((demo_dir / "g1" / "whole_body_tracking").glob("*.npz")):
        feats = encode_trajectory(from_mjlab_npz(path)).features
        text = "a person lifts a box" if "box" in path.name else "a person crawls up a slope"
        for s in range(0, max(1, len(feats) - 60), 40):
            clips.append(MotionClip(feats[s : s + 120], (text,)))
    return clips


@pytest.fixture(scope="session")
def feature_stats(feature_clips: list[MotionClip]) -> tuple[np.ndarray, np.ndarray]:
    """HumanML3D-style mean/std over ``feature_clips``."""
    return feature_statistics([c.features for c in feature_clips])


@pytest.fixture(scope="session")
def tiny_checkpoint(feature_clips, feature_stats, tmp_path_factory) -> Path:
    """A ``tiny`` prior trained 40 steps on ``feature_clips`` (real training, small model)."""
    mean, std = feature_stats
    out = tmp_path_factory.mktemp("prior") / "ck"
    train(
        out,
        {"g1": feature_clips},
        {"g1": 1.0},
        mean,
        std,
        replace(TRAIN_PRESETS["tiny"], steps=40),
        progress=False,
    )
    return out
