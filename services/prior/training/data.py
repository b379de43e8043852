"""Training data for the prior: clips of features + texts, named mixtures, and training hints.

A *mixture* names robot-space datasets with weights (the paper's AMASS / +Nymeria / Full-Mix
variants are mixtures): each batch row picks a dataset by weight, then a clip uniformly.
Training hints are drawn from the ground-truth keypoints of a clip: a random subset of 1–4
keypoints at a random density (one frame, a sparse set, a range, every frame), so multi-joint
control is in-distribution (OmniControl trains the same way).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from protos.embodiment import NUM_FEATURE_KEYPOINTS
from protos.motion import FEATURE_DIM, MAX_FRAMES, decode_keypoints_torch

__all__ = ["Batch", "MixtureSampler", "MotionClip", "load_mixture", "sample_hints"]


@dataclass(frozen=True)
class MotionClip:
    """One training clip.

    Attributes:
        features: (N, 263) raw (unnormalised) features, N ≤ 200.
        texts: Captions (may be empty: the clip then trains the unconditional model).
    """

    features: np.ndarray
    texts: tuple[str, ...]


@dataclass
class Batch:
    """A padded batch. x0: (B, N, 263) normalised; frame_mask: (B, N) bool; texts: (B,)."""

    x0: torch.Tensor
    frame_mask: torch.Tensor
    texts: list[str]


class MixtureSampler:
    """Weighted mixture of named clip lists; pads each batch to its longest clip.

    With ``min_crop`` each drawn clip is cut to a random window of at least that many frames
    (cheaper steps on a CPU, and every length up to the clip's is seen in training).
    """

    def __init__(
        self,
        datasets: dict[str, Sequence[MotionClip]],
        weights: dict[str, float],
        mean: np.ndarray,
        std: np.ndarray,
        seed: int = 0,
        min_crop: int | None = None,
    ) -> None:
        names = [n for n in datasets if len(datasets[n]) and weights.get(n, 0.0) > 0]
        if not names:
            raise ValueError("mixture: no dataset with clips and a positive weight")
        self.names = names
        w = np.array([weights[n] for n in names], dtype=np.float64)
        self.probs = w / w.sum()
        self.datasets = datasets
        self.mean = torch.as_tensor(mean, dtype=torch.float32)
        self.std = torch.as_tensor(std, dtype=torch.float32)
        self.rng = np.random.default_rng(seed)
        self.min_crop = min_crop

    def _crop(self, features: np.ndarray) -> np.ndarray:
        n = len(features)
        if self.min_crop is None or n <= self.min_crop:
            return features
        length = int(self.rng.integers(self.min_crop, n + 1))
        start = int(self.rng.integers(0, n - length + 1))
        return features[start : start + length]

    def batch(self, size: int) -> Batch:
        """Draw ``size`` clips (with replacement) and one caption per clip."""
        clips = []
        for _ in range(size):
            ds = self.datasets[self.names[int(self.rng.choice(len(self.names), p=self.probs))]]
            clip = ds[int(self.rng.integers(len(ds)))]
            clips.append(MotionClip(self._crop(clip.features), clip.texts))
        N = min(MAX_FRAMES, max(len(c.features) for c in clips))
        x = torch.zeros(size, N, FEATURE_DIM)
        mask = torch.zeros(size, N, dtype=torch.bool)
        texts = []
        for i, c in enumerate(clips):
            n = min(N, len(c.features))
            x[i, :n] = (torch.as_tensor(c.features[:n], dtype=torch.float32) - self.mean) / self.std
            mask[i, :n] = True
            texts.append(c.texts[int(self.rng.integers(len(c.texts)))] if c.texts else "")
        return Batch(x, mask, texts)


def sample_hints(
    features: torch.Tensor, frame_mask: torch.Tensor, generator: torch.Generator, p_none: float = 0.1
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random control signals from ground-truth raw features.

    Args:
        features: (B, N, 263) raw features.
        frame_mask: (B, N) real frames.
        generator: RNG.
        p_none: Probability a row gets no hint at all.

    Returns:
        ``(hint, mask)``: (B, N, 22, 3) start-frame targets (m) and (B, N, 22) bool.
    """
    B, N, _ = features.shape
    kp = decode_keypoints_torch(features)
    mask = torch.zeros(B, N, NUM_FEATURE_KEYPOINTS, dtype=torch.bool)
    for b in range(B):
        if float(torch.rand((), generator=generator)) < p_none:
            continue
        n = int(frame_mask[b].sum())
        joints = torch.randperm(NUM_FEATURE_KEYPOINTS, generator=generator)[
            : int(torch.randint(1, 5, (), generator=generator))
        ]
        mode = int(torch.randint(0, 4, (), generator=generator))
        if mode == 0:  # one keyframe
            frames = torch.randint(0, n, (1,), generator=generator)
        elif mode == 1:  # sparse keyframes
            k = int(torch.randint(2, max(3, n // 10 + 1), (), generator=generator))
            frames = torch.randperm(n, generator=generator)[:k]
        elif mode == 2:  # a contiguous range
            a = int(torch.randint(0, n, (), generator=generator))
            frames = torch.arange(a, min(n, a + int(torch.randint(1, n + 1, (), generator=generator))))
        else:  # every frame
            frames = torch.arange(n)
        for j in joints:
            mask[b, frames, j] = True
    hint = torch.where(mask[..., None], kp, torch.zeros_like(kp))
    return hint, mask


def load_mixture(
    specs: Sequence[str], split: str | None = "train"
) -> tuple[dict[str, list[MotionClip]], dict[str, float], np.ndarray, np.ndarray]:
    """Read ``DIR[=WEIGHT]`` dataset specs into a mixture; mean/std from the first dataset.

    The paper's variants are mixtures of robot-space datasets (AMASS, +Nymeria, Full-Mix); the
    statistics of the first dataset normalise all of them, so list the broadest first.
    """
    from pathlib import Path

    from protos.errors import InvalidInput
    from protos.robot_dataset import RobotSpaceDataset

    datasets: dict[str, list[MotionClip]] = {}
    weights: dict[str, float] = {}
    mean = std = None
    for i, spec in enumerate(specs):
        path, _, w = spec.partition("=")
        try:
            weight = float(w) if w else 1.0
        except ValueError:
            raise InvalidInput(f"--dataset[{i}]", f"weight must be a number, got {w!r}") from None
        if not weight > 0:
            raise InvalidInput(f"--dataset[{i}]", f"weight must be > 0, got {weight}")
        if not (Path(path) / "manifest.json").is_file():
            raise InvalidInput(f"--dataset[{i}]", f"{path} is not a robot-space dataset (no manifest.json)")
        ds = RobotSpaceDataset(path, split=split)
        name = Path(path).name
        datasets[name] = [
            MotionClip(s.features[: s.length], tuple(t.text for t in s.texts if t.text)) for s in ds
        ]
        weights[name] = weight
        if mean is None:
            mean, std = ds.mean, ds.std
    assert mean is not None and std is not None
    return datasets, weights, mean, std
