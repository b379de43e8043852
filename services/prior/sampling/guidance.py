"""Spatial constraints and the guidance presets used at sampling time.

A constraint set is a dense control signal c (N, 22, 3) in the clip's start frame (metres) with an
explicit boolean mask (N, 22) — never inferred from zeros. The guidance loss is OmniControl's:
the sum over constrained entries of the L2 distance between decoded keypoints and targets.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from protos.embodiment import FEATURE_KEYPOINT_NAMES, NUM_FEATURE_KEYPOINTS, SMPL_PARENTS
from protos.errors import InvalidInput
from protos.motion import decode_keypoints_torch

__all__ = [
    "PRESETS",
    "Constraint",
    "GuidancePreset",
    "bone_lengths",
    "bone_loss",
    "constraint_error",
    "constraint_loss",
    "dense_hints",
    "omnicontrol_step",
]


@dataclass(frozen=True)
class Constraint:
    """One keypoint held at positions over frames.

    Attributes:
        keypoint: A name of ``protos.embodiment.FEATURE_KEYPOINT_NAMES``.
        frames: Frame indices at 20 fps (start frame t = 0).
        xyz: One (3,) position for all frames, or one per frame, m, start frame.
    """

    keypoint: str
    frames: tuple[int, ...]
    xyz: tuple[tuple[float, float, float], ...]


def dense_hints(constraints: list[Constraint], num_frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Constraints → (N, 22, 3) targets and (N, 22) bool mask; rejects bad names and frames."""
    hint = torch.zeros(num_frames, NUM_FEATURE_KEYPOINTS, 3)
    mask = torch.zeros(num_frames, NUM_FEATURE_KEYPOINTS, dtype=torch.bool)
    for i, c in enumerate(constraints):
        if c.keypoint not in FEATURE_KEYPOINT_NAMES:
            raise InvalidInput(f"constraints.{i}.keypoint", f"unknown keypoint {c.keypoint!r}")
        k = FEATURE_KEYPOINT_NAMES.index(c.keypoint)
        if not c.frames:
            raise InvalidInput(f"constraints.{i}.frames", "at least one frame is needed")
        if len(c.xyz) not in (1, len(c.frames)):
            raise InvalidInput(
                f"constraints.{i}.xyz", f"give 1 or {len(c.frames)} positions, got {len(c.xyz)}"
            )
        for j, f in enumerate(c.frames):
            if not 0 <= f < num_frames:
                raise InvalidInput(
                    f"constraints.{i}.frames", f"frame {f} is outside the clip [0, {num_frames})"
                )
            p = c.xyz[0 if len(c.xyz) == 1 else j]
            if not all(torch.isfinite(torch.tensor(p))):
                raise InvalidInput(f"constraints.{i}.xyz", "positions must be finite")
            hint[f, k] = torch.tensor(p)
            mask[f, k] = True
    return hint, mask


def constraint_loss(keypoints: torch.Tensor, hint: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """OmniControl's guidance loss per sample: Σ over constrained entries of ‖p − c‖₂, (B,)."""
    d = torch.linalg.vector_norm(keypoints - hint, dim=-1) * mask.to(keypoints.dtype)
    return d.flatten(1).sum(dim=1)


def constraint_error(features: torch.Tensor, hint: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean L2 error (m) on constrained entries per sample, from unnormalised features (B, N, 263)."""
    kp = decode_keypoints_torch(features)
    d = torch.linalg.vector_norm(kp - hint, dim=-1) * mask.to(kp.dtype)
    return d.flatten(1).sum(1) / mask.flatten(1).sum(1).clamp(min=1)


@dataclass(frozen=True)
class GuidancePreset:
    """How to sample (serialisable; names are API values)."""

    name: str
    sampler: str = "ddim"
    """``ddpm`` (ancestral) or ``ddim`` (deterministic, η = 0)."""
    steps: int = 50
    """Sampling steps (respaced from the 1000 training steps)."""
    cfg_scale: float = 2.5
    """Classifier-free guidance scale (paper: 2.5)."""
    target: str = "x0"
    """``mean``: OmniControl's edit of the posterior mean; ``x0``: edit of the x0 prediction."""
    inner_iters: int = 10
    """Gradient iterations per step."""
    late_inner_iters: int = 10
    """Gradient iterations when the training step is below ``late_step`` (OmniControl: 500 below 10)."""
    late_step: int = 10
    """Training-step threshold for ``late_inner_iters``."""
    step_scale: float = 20.0
    """OmniControl's τ = (step_scale / K) · σ²_t for ``mean`` (K: see :func:`omnicontrol_step`);
    for ``x0`` Adam's step on raw features."""
    min_variance: float = 0.01
    """Floor of σ²_t in OmniControl's step size."""
    final_iters: int = 0
    """Extra gradient iterations on the final x0 (``x0`` preset), stopping early at ``tolerance_m``."""
    tolerance_m: float = 0.01
    """Early stop: every constrained entry within this distance."""
    bone_weight: float = 0.0
    """``x0`` guidance only: weight of keeping every parent–child keypoint distance at its value
    before the edit (:func:`bone_loss`), so a dragged wrist pulls its elbow and shoulder along
    instead of stretching the forearm; 0 leaves it out (OmniControl has no such term)."""

    def to_dict(self) -> dict:
        """JSON-ready view."""
        return asdict(self)


_PAIRS = tuple((p, k) for k, p in enumerate(SMPL_PARENTS) if p >= 0)
_PARENT = torch.tensor([p for p, _ in _PAIRS])
_CHILD = torch.tensor([k for _, k in _PAIRS])


def bone_lengths(keypoints: torch.Tensor) -> torch.Tensor:
    """Parent–child keypoint distances (..., 21) of (..., 22, 3) keypoints (``SMPL_PARENTS`` tree)."""
    return torch.linalg.vector_norm(keypoints[..., _CHILD, :] - keypoints[..., _PARENT, :], dim=-1)


def bone_loss(keypoints: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    """Σ over frames and bones of (length − reference length)², per sample (B,).

    Args:
        keypoints: (B, N, 22, 3) decoded keypoints being edited.
        reference: (B, N, 21) bone lengths to keep (those before the edit).
    """
    return ((bone_lengths(keypoints) - reference) ** 2).flatten(1).sum(dim=1)


def omnicontrol_step(mask: torch.Tensor, variance: float, preset: GuidancePreset) -> torch.Tensor:
    """OmniControl's per-sample guidance step τ = (20 / K) · max(σ²_t, floor), shape (B, 1, 1).

    K is the number of constrained frames of the sample's most constrained keypoint (OmniControl's
    ``calc_grad_scale``: a single keyframe gets 20·σ², a dense 200-frame trajectory 0.1·σ²), so the
    total pull of the summed-L2 loss does not grow with the number of constrained frames.

    Args:
        mask: (B, N, 22) bool constraint mask.
        variance: σ²_t, the posterior variance of the current step.
        preset: Supplies ``step_scale`` (20) and ``min_variance`` (0.01).
    """
    k = mask.sum(dim=1).amax(dim=-1).clamp(min=1).to(torch.float32)
    return (preset.step_scale / k * max(variance, preset.min_variance)).view(-1, 1, 1)


PRESETS: dict[str, GuidancePreset] = {
    "omnicontrol": GuidancePreset(
        name="omnicontrol", sampler="ddpm", steps=1000, target="mean", inner_iters=10, late_inner_iters=500
    ),
    "fast": GuidancePreset(
        name="fast",
        sampler="ddim",
        steps=20,
        target="x0",
        inner_iters=3,
        late_inner_iters=3,
        step_scale=0.01,
        final_iters=200,
        bone_weight=1.0,
    ),
}
"""``omnicontrol``: the published algorithm (1000 DDPM steps, 10 inner iterations, 500 for t < 10).
``fast`` (default): 20 DDIM steps, guidance on the x0 prediction each step, then a refinement of the
final x0 that stops as soon as every constraint is within 1 cm; both edits keep the bone lengths."""
