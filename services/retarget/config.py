"""Retargeting configuration: costs, solver, buckets and thresholds — every number named."""

from __future__ import annotations

from dataclasses import dataclass, field

from pydantic import Field

from services.common.kinematics.solver import SolverOptions, TrackingWeights
from services.common.settings import CommonSettings

__all__ = ["CHAIN_PAIRS", "RetargetConfig", "RetargetSettings"]

CHAIN_PAIRS: tuple[tuple[str, str], ...] = (
    ("pelvis", "left_hip"),
    ("pelvis", "right_hip"),
    ("left_hip", "left_knee"),
    ("right_hip", "right_knee"),
    ("left_knee", "left_ankle"),
    ("right_knee", "right_ankle"),
    ("pelvis", "left_shoulder"),
    ("pelvis", "right_shoulder"),
    ("left_shoulder", "left_elbow"),
    ("right_shoulder", "right_elbow"),
    ("left_elbow", "left_wrist"),
    ("right_elbow", "right_wrist"),
    ("left_hip", "right_hip"),
    ("left_shoulder", "right_shoulder"),
)
"""Kinematic-chain neighbours among the 13 retargeting joints, for the relative costs."""


@dataclass(frozen=True)
class RetargetConfig:
    """How one clip is retargeted (``services.retarget.retargeter``)."""

    fps: float = 30.0
    """Rate the optimisation runs at (and of the output trajectories), Hz."""
    buckets: tuple[int, ...] = (32, 64, 128)
    """Padded window lengths, frames: one compilation per bucket (and batch size)."""
    batch_size: int = 2
    """Windows solved together (vmap); short batches are padded with masked windows. The cost is
    linear in batch × bucket frames, so small batches waste least on single clips (a clip pads at
    most one window); 2 × 128 frames per call keeps the per-call overhead small (a batch of 1 was
    ~20 % slower per frame on the demo clips). Datasets fill any batch size."""
    window_overlap: int = 8
    """Frames shared by consecutive windows of a long clip, cross-faded when stitching (the
    per-frame warm start makes neighbouring windows agree, so a short overlap suffices)."""
    default_human_height_m: float = 1.78
    """Subject height when the source does not give one (holosoma's default for its mocap)."""
    contact_height_m: float = 0.06
    """A source foot (toe, else ankle − its rest height) is in contact below this height..."""
    contact_speed_mps: float = 0.4
    """... and slower than this horizontal speed."""
    weights: TrackingWeights = field(
        default_factory=lambda: TrackingWeights(
            absolute=3.0, relative=0.3, direction=0.05, ground_slip=20.0, floor=20.0, scale=100.0
        )
    )
    """Cost weights of the shared optimiser: absolute keypoints dominate (the relative and direction
    terms only shape what positions leave open); soles near the floor must not slide
    (``ground_slip``) nor sink (``floor``: ≤ 2 mm on the demo clips); the scale stays within
    ~0.2 % of robot height / subject height unless the whole clip asks otherwise (the loss is a
    per-frame mean, so the one scale term needs a large weight). Measured on the five climbing
    demo clips, ``docs/benchmarks.md``."""
    solver: SolverOptions = field(
        default_factory=lambda: SolverOptions(
            iterations=40,
            lr_q=0.01,
            lr_root_pos=0.0025,
            lr_root_rot=0.0025,
            warmup_steps=4,
            robust_delta_m=0.01,
        )
    )
    """Solver settings: 4 per-frame Gauss-Newton steps (8 change the final keypoint error by < 0.6 mm
    on the demo clips, and cost ~25 % more time), then 40 small projected-Adam steps that finish
    the fit and add the terms coupling frames (foot slip, smoothness, speed limits); keypoint distances
    above 1 cm count linearly (pseudo-Huber), so a structurally unreachable keypoint (the pelvis
    site, ~8 cm from the mocap hip joint) does not drag the hands and feet off their targets."""


class RetargetSettings(CommonSettings):
    """Service settings, env prefix ``DREAMCTL_RETARGET_`` for its own fields."""

    model_config = CommonSettings.model_config | {"env_prefix": "DREAMCTL_RETARGET_"}

    concurrency: int = Field(default=1, ge=1, le=64, description="jobs a worker process runs at once")
    """Worker concurrency (``dreamctl retarget worker --concurrency``)."""
