"""Retargeting configuration: costs, solver, buckets and thresholds — every number named."""

from __future__ import annotations

from dataclasses import dataclass, field

from pydantic import Field

from services.common.kinematics import retarget as shared
from services.common.kinematics.retarget import CHAIN_PAIRS
from services.common.kinematics.solver import SolverOptions, TrackingWeights
from services.common.settings import CommonSettings

__all__ = ["CHAIN_PAIRS", "RetargetConfig", "RetargetSettings"]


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
    contact_height_m: float = shared.CONTACT_HEIGHT_M
    """A source foot (toe, else ankle − its rest height) is in contact below this height..."""
    contact_speed_mps: float = shared.CONTACT_SPEED_MPS
    """... and slower than this horizontal speed."""
    weights: TrackingWeights = field(default_factory=shared.default_weights)
    """Cost weights of the shared optimiser (``services.common.kinematics.retarget.default_weights``,
    shared with the prior's prompt-calibration baseline)."""
    solver: SolverOptions = field(default_factory=shared.default_solver_options)
    """Solver settings (``services.common.kinematics.retarget.default_solver_options``)."""


class RetargetSettings(CommonSettings):
    """Service settings, env prefix ``DREAMCTL_RETARGET_`` for its own fields."""

    model_config = CommonSettings.model_config | {"env_prefix": "DREAMCTL_RETARGET_"}

    concurrency: int = Field(default=1, ge=1, le=64, description="jobs a worker process runs at once")
    """Worker concurrency (``dreamctl retarget worker --concurrency``)."""
