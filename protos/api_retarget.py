"""HTTP schemas of the retarget service: dataset build requests, their options, status responses.

The option models double as the configuration of the processing, filter and split steps
(``services.retarget.processing`` / ``filters`` / ``dataset``): one definition, with every
threshold named and documented here, recorded verbatim in each dataset's ``manifest.json``.

Example request (``POST /v1/datasets``)::

    {"name": "omomo-climb",
     "sources": [{"format": "intermimic", "path": "demo/omomo/*.pt", "weight": 1.0},
                 {"format": "mocap53", "path": "demo/climb/seq_*/*.npy",
                  "options": {"texts": {"sidecar": true}}}],
     "options": {"split": {"train": 0.8, "val": 0.1, "test": 0.1}}}
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from protos.motion import MAX_FRAMES

__all__ = [
    "DATASET_NAME_PATTERN",
    "ClipRejection",
    "CreateDatasetRequest",
    "CreateDatasetResponse",
    "DatasetCounts",
    "DatasetList",
    "DatasetOptions",
    "DatasetSource",
    "DatasetStatus",
    "DatasetStatusName",
    "FilterOptions",
    "FormatName",
    "ItemFailure",
    "ProcessingOptions",
    "Progress",
    "RejectReason",
    "SplitOptions",
]

FormatName = Literal["amass", "bvh", "g1", "humanml3d", "intermimic", "mocap53", "xsens"]
"""Ingest formats (``services.retarget.formats.FORMATS``; a test keeps the two in step)."""

DATASET_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
"""Dataset names: a file-name-safe word of 1–64 characters (it becomes the dataset id)."""

_FROZEN = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
"""Request models: immutable, no unknown fields, every float finite (``protos.api.FiniteFloat``)."""

MAX_DISTANCE_M = 10.0
"""Upper bound of the distance thresholds, m: a body-sized error (the G1 is 1.3 m tall) already
rejects nothing, so larger limits are typing mistakes."""
MAX_SOURCE_WEIGHT = 1000.0
"""Largest sampling weight of a source relative to the others (weights are relative)."""


class ProcessingOptions(BaseModel):
    """Retargeted trajectory → training windows (``services.retarget.processing``)."""

    model_config = _FROZEN

    window_frames: int = Field(default=MAX_FRAMES, ge=2, le=MAX_FRAMES)
    """Feature rows per window at most (a window holds ``window_frames + 1`` trajectory frames):
    200 = 10 s at 20 fps, the longest clip the prior takes (``protos.motion.MAX_FRAMES``)."""
    overlap_frames: int = Field(default=40, ge=0)
    """Frames shared by consecutive windows of a clip longer than a window: 40 = 2 s at 20 fps, so
    every transition of a long clip appears away from a window edge at least once."""
    min_frames: int = Field(default=40, ge=1)
    """Clips with fewer feature rows are rejected (``too_short``): 40 = 2 s at 20 fps, HumanML3D's
    ``min_motion_len`` for its t2m loader."""
    text_min_overlap: float = Field(default=0.5, gt=0.0, le=1.0)
    """A timed text goes with a window when at least this fraction of its span, or of the
    window, lies inside the window (half: a caption whose action is mostly cut off is dropped)."""

    @model_validator(mode="after")
    def _consistent(self) -> ProcessingOptions:
        if self.overlap_frames >= self.window_frames:
            raise ValueError(
                f"overlap_frames {self.overlap_frames} must be < window_frames {self.window_frames}"
            )
        if self.min_frames > self.window_frames:
            raise ValueError(f"min_frames {self.min_frames} must be <= window_frames {self.window_frames}")
        return self


class FilterOptions(BaseModel):
    """Feasibility filters of a dataset build (``services.retarget.filters``); None disables one.

    The metric thresholds reject only gross failures: measured on the demo clips, the retargeted
    OMOMO and climbing clips have a mean keypoint error of 0.04–0.12 m (max 0.13–0.56 m), a skating
    ratio of 0.03–0.35 (their sources 0.00–0.18; holosoma's own G1 retarget of OMOMO sub3 measures
    0.40), floor penetration ≤ 7 mm and no limit or velocity violations.
    """

    model_config = _FROZEN

    exclude_keywords: tuple[str, ...] | None = None
    """Clips whose texts, name or source mention one of these words are excluded before
    retargeting (paper §III-A, PHC's feasibility filter); None = ``texts.DEFAULT_EXCLUDE_KEYWORDS``,
    ``[]`` = keep everything."""
    max_kp_err_mean_m: float | None = Field(default=0.15, gt=0.0, le=MAX_DISTANCE_M)
    """Largest mean distance of the 13 retargeting keypoints to the scaled source, m (demo ≤ 0.12).
    Not applied to robot-native (g1) clips, which have no source."""
    max_kp_err_max_m: float | None = Field(default=0.75, gt=0.0, le=MAX_DISTANCE_M)
    """Largest single keypoint distance to the scaled source over the clip, m (demo ≤ 0.56)."""
    max_skate_ratio: float | None = Field(default=0.5, ge=0.0, le=1.0)
    """Largest foot-skating ratio of the robot (``protos.metrics.foot_skating_ratio``)."""
    max_skate_excess: float | None = Field(default=0.25, ge=0.0, le=1.0)
    """Largest skating ratio of the robot minus that of its scaled source: skating the
    retargeting added (demo ≤ 0.17). Not applied to g1 clips."""
    max_penetration_m: float | None = Field(default=0.05, ge=0.0, le=MAX_DISTANCE_M)
    """Deepest sole point below the floor, m (demo ≤ 0.007; 5 cm is a sunk foot)."""
    max_limit_violations: int | None = Field(default=0, ge=0)
    """Joint position entries outside the MJCF limits (the solver projects onto them: 0)."""
    max_velocity_violations: int | None = Field(default=0, ge=0)
    """(Transition, joint) entries faster than the URDF velocity limits (DESIGN.md)."""

    @field_validator("exclude_keywords")
    @classmethod
    def _keywords(cls, value: tuple[str, ...] | None) -> tuple[str, ...] | None:
        if value is not None and any(not k.strip() for k in value):
            raise ValueError("keywords must be non-empty strings")
        return value


class SplitOptions(BaseModel):
    """Train/val/test split by source file (``services.retarget.dataset.split_of``)."""

    model_config = _FROZEN

    train: float = Field(default=0.9, ge=0.0, le=1.0)
    """Fraction of source files (by hash, not by count) in the training split."""
    val: float = Field(default=0.05, ge=0.0, le=1.0)
    """Fraction in the validation split."""
    test: float = Field(default=0.05, ge=0.0, le=1.0)
    """Fraction in the test split."""
    salt: str = Field(default="", max_length=64)
    """Mixed into the hash; change it to draw a different (still deterministic) split."""

    @model_validator(mode="after")
    def _sums_to_one(self) -> SplitOptions:
        total = self.train + self.val + self.test
        if not math.isclose(total, 1.0, abs_tol=1e-6):
            raise ValueError(f"train + val + test must be 1, got {total:g}")
        return self


class DatasetOptions(BaseModel):
    """Everything of a build besides its sources."""

    model_config = _FROZEN

    processing: ProcessingOptions = Field(default_factory=ProcessingOptions)
    """Windowing and text re-timing."""
    filters: FilterOptions = Field(default_factory=FilterOptions)
    """Feasibility filters."""
    split: SplitOptions = Field(default_factory=SplitOptions)
    """Split ratios."""
    retarget: dict[str, Any] = Field(default_factory=dict)
    """Overrides of ``services.retarget.config.RetargetConfig`` fields (nested ``solver`` and
    ``weights`` objects allowed), e.g. ``{"buckets": [64], "batch_size": 2}``; validated on submit."""
    shard_windows: int = Field(default=1024, ge=1, le=1_000_000)
    """Windows per shard file."""


class DatasetSource(BaseModel):
    """One source of a build: a format and a path or glob under the data roots."""

    model_config = _FROZEN

    format: FormatName
    """Registered format name (``services.retarget.formats.FORMATS``)."""
    path: str = Field(min_length=1, max_length=4096)
    """File, directory or glob (``**`` recurses), absolute or relative to a data root."""
    options: dict[str, Any] = Field(default_factory=dict)
    """``FormatOptions`` of the format (``texts``, ``fps``, ``subject_height``, ...)."""
    weight: float = Field(default=1.0, gt=0.0, le=MAX_SOURCE_WEIGHT)
    """Sampling weight of this source's windows in training (stored per window)."""


class CreateDatasetRequest(BaseModel):
    """Body of ``POST /v1/datasets``."""

    model_config = _FROZEN

    name: str | None = Field(default=None, pattern=DATASET_NAME_PATTERN)
    """Dataset name, which becomes its id; None derives the id from a hash of the request."""
    sources: list[DatasetSource] = Field(min_length=1, max_length=256)
    """Where the clips come from."""
    options: DatasetOptions = Field(default_factory=DatasetOptions)
    """Processing, filters, split, retargeting overrides."""


class CreateDatasetResponse(BaseModel):
    """Body of ``POST /v1/datasets`` (201 when created, 200 when the same build already existed)."""

    id: str
    """Dataset id."""
    items: int
    """Source files found (one job each)."""
    created: bool
    """False when an identical request had already created this dataset."""


DatasetStatusName = Literal["queued", "running", "finalising", "succeeded", "failed"]


class Progress(BaseModel):
    """Items (source files) processed so far."""

    done: int = Field(ge=0)
    """Items finished (succeeded or failed with a reason)."""
    total: int = Field(ge=0)
    """Items of the build."""


class DatasetCounts(BaseModel):
    """What the finished items hold (final once the dataset is built)."""

    sources: int = Field(default=0, ge=0)
    """Source files finished."""
    clips: int = Field(default=0, ge=0)
    """Clips accepted."""
    windows: int = Field(default=0, ge=0)
    """Training windows of the accepted clips."""
    frames: int = Field(default=0, ge=0)
    """Feature rows (20 fps) of those windows."""
    rejected: int = Field(default=0, ge=0)
    """Clips rejected by a filter (keywords, metrics, too short)."""
    failed: int = Field(default=0, ge=0)
    """Files or clips that could not be read or retargeted."""


class RejectReason(BaseModel):
    """Why a filter rejected a clip."""

    filter: str
    """Filter name: ``exclude_keywords``, ``too_short`` or a ``FilterOptions`` field."""
    value: float | str
    """What was measured (or the keyword found)."""
    threshold: float | str | None = None
    """The limit it broke."""
    message: str = ""
    """Human-readable explanation."""


class ClipRejection(BaseModel):
    """A rejected clip and every filter it failed."""

    clip_id: str
    """Clip id (``<source id>/<clip name>``)."""
    reasons: list[RejectReason]
    """Filters that rejected it."""


class ItemFailure(BaseModel):
    """A file or clip that could not be processed."""

    source_id: str
    """Source file id (``<format>:<path relative to its data root>``)."""
    clip: str | None = None
    """Clip name, when one clip of a file failed."""
    field: str | None = None
    """Input at fault, when known."""
    reason: str
    """What went wrong."""


class DatasetStatus(BaseModel):
    """Body of ``GET /v1/datasets/{id}``."""

    id: str
    """Dataset id."""
    name: str | None = None
    """Name given at creation."""
    status: DatasetStatusName
    """``queued`` → ``running`` → ``finalising`` → ``succeeded`` (or ``failed``: finalisation
    failed, or no clip was accepted — every item failed or was rejected; per-file failures alone
    do not fail a build: it succeeds with them listed in ``failures``)."""
    progress: Progress
    """Items done / total."""
    counts: DatasetCounts
    """Clips, windows, frames, rejections, failures so far."""
    failures: list[ItemFailure] = Field(default_factory=list)
    """Files or clips that failed, with reasons."""
    rejected: list[ClipRejection] = Field(default_factory=list)
    """Clips the filters rejected, with reasons."""
    error: str | None = None
    """Why finalisation failed, if it did."""
    path: str | None = None
    """Directory of the finished dataset, relative to ``DREAMCTL_HOME`` (``datasets/<id>``; no
    response names an absolute server path)."""
    created_at: datetime
    """When the build was submitted."""


class DatasetList(BaseModel):
    """Body of ``GET /v1/datasets``."""

    datasets: list[DatasetStatus]
    """Every dataset, newest first (``failures`` and ``rejected`` left empty here)."""
