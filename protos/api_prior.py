"""HTTP schemas of the prior server: sampling requests, task listings, reference batches.

Frames and units follow DESIGN.md: constraint positions are in the clip's *start frame* (z up,
facing +x, pelvis above the origin at t = 0, floor at z = 0), metres; frame indices count 20 fps
frames from t = 0; quaternions are w, x, y, z.

``POST /v1/samples`` (synchronous, small)::

    {"text": "a person punches forward with the right hand", "length_s": 6.0,
     "constraints": [{"keypoint": "right_wrist", "frames": [100], "xyz": [0.45, -0.1, 1.1]}],
     "num_samples": 4, "seed": 0, "guidance": "fast",
     "filters": [{"name": "root_height"}], "return": ["trajectory", "keypoints"]}

Its JSON answer is :class:`SampleResponse`. With ``Accept: application/x-npz`` the answer is one
``.npz`` (:data:`SAMPLES_NPZ_SCHEMA`) holding, for S samples of T frames: ``root_pos`` (S, T, 3),
``root_quat`` (S, T, 4), ``joint_pos`` (S, T, 29), ``hand_state`` (S, T, 2) when trajectories were
asked for; ``keypoints`` (S, T, 22, 3) and ``features`` (S, T, 263) when asked for;
``constraint_error_m`` (S,) — measured on the robot trajectory, NaN where no trajectory was made —
and ``decoded_constraint_error_m`` (S,) — on the decoded keypoints; ``kept`` (S,) (1 kept, 0
rejected, -1 no filters ran); ``joint_names`` (29,), ``fps`` (), ``schema`` () and ``summary`` ()
— the JSON :class:`SampleResponse` without its arrays.

A free request is judged by :data:`DEFAULT_SAMPLE_FILTERS` (physical plausibility) unless it sets
``default_filters`` to false (e.g. for a jump, whose feet leave the floor) or names the filter
itself with its own parameters. With ``max_draws`` above ``num_samples`` rejected samples are
replaced by new draws (seeds (seed, j) for j = num_samples, num_samples + 1, …) until
``num_samples`` are kept or ``max_draws`` samples were drawn; ``samples`` lists every draw, kept or
not, and ``num_accepted`` / ``num_rejected`` count them.

``POST /v1/batches`` (:class:`CreateBatchRequest`) starts a reference batch on the
``prior-batch`` stream; ``GET /v1/batches/{id}`` is :class:`BatchStatus`; ``GET
/v1/batches/{id}/trajectories?offset=&limit=`` is a :class:`TrajectoryPage`, or with ``Accept:
application/x-npz`` one ``.npz`` (:data:`PAGE_NPZ_SCHEMA`): ``index`` (P,), ``root_pos`` (P, T, 3),
``root_quat`` (P, T, 4), ``joint_pos`` (P, T, 29), ``hand_state`` (P, T, 2), ``joint_names``, ``fps``,
``schema``, ``items`` () — JSON list of ``{index, instance, filters}`` — and ``page`` () — JSON
``{batch, offset, limit, total, next_offset}``. A finished batch is an immutable artifact
``<home>/batches/<id>/`` (``manifest.json`` + ``trajectories/NNNNNN.npz`` RobotTrajectory files,
each with its task instance in ``meta["task"]`` and its filter verdicts in ``meta["filters"]``).

``POST /v1/trainings`` (:class:`PriorTrainRequest`) queues the training of a new prior on the
``prior-train`` stream; ``GET /v1/trainings/{id}`` and ``DELETE /v1/trainings/{id}`` (cancel) are
:class:`PriorTrainStatus`. A finished training is the checkpoint ``<home>/checkpoints/<model>/``,
usable by id in ``model`` of the sampling and batch requests without restarting anything.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from protos.api import FiniteFloat
from protos.embodiment import FEATURE_KEYPOINT_NAMES, JOINT_NAMES
from protos.errors import InvalidInput
from protos.jobs import JobStatus
from protos.motion import FEATURE_FPS, MAX_FRAMES
from protos.tasks import FilterSpec, TaskName
from protos.trajectory import RobotTrajectory

__all__ = [
    "BATCH_MANIFEST_SCHEMA",
    "DEFAULT_SAMPLE_FILTERS",
    "MAX_CONSTRAINTS",
    "MAX_DRAWS_PER_REQUEST",
    "MAX_LENGTH_S",
    "MAX_LOSS_POINTS",
    "MAX_POSITION_M",
    "MAX_SAMPLES_PER_REQUEST",
    "NPZ_MEDIA_TYPE",
    "PAGE_NPZ_SCHEMA",
    "SAMPLES_NPZ_SCHEMA",
    "BatchCreated",
    "BatchStatus",
    "BatchTrajectory",
    "ConstraintError",
    "ConstraintSpec",
    "CreateBatchRequest",
    "FilterResult",
    "GuidanceName",
    "KeypointName",
    "ModelInfo",
    "ModelList",
    "PageInfo",
    "PriorTrainRequest",
    "PriorTrainStatus",
    "ReturnField",
    "SampleRequest",
    "SampleResponse",
    "SampleResult",
    "SampleTimings",
    "TaskInfo",
    "TaskList",
    "TrainPresetName",
    "TrajectoryArrays",
    "TrajectoryPage",
    "batch_item_trajectory",
    "decode_page_npz",
    "encode_page_npz",
    "num_frames_of",
]

NPZ_MEDIA_TYPE = "application/x-npz"
"""``Accept`` value that asks for ``.npz`` instead of JSON."""
SAMPLES_NPZ_SCHEMA = "dreamctl.prior_samples/1"
"""``schema`` entry of a ``/v1/samples`` npz answer."""
PAGE_NPZ_SCHEMA = "dreamctl.prior_batch_page/1"
"""``schema`` entry of a ``/v1/batches/{id}/trajectories`` npz page."""
BATCH_MANIFEST_SCHEMA = "dreamctl.prior_batch/1"
"""``schema`` of a batch artifact's ``manifest.json``."""

MAX_LENGTH_S = MAX_FRAMES / FEATURE_FPS
"""Longest clip, s: 200 frames at 20 fps (the prior's limit, DESIGN.md)."""
MAX_SAMPLES_PER_REQUEST = 16
"""Most samples one synchronous request may ask for (bigger jobs are batches); servers may set less."""
MAX_CONSTRAINTS = 64
"""Most constraint entries per request."""
MAX_DRAWS_PER_REQUEST = 64
"""Most samples one synchronous request may draw when it replaces rejected ones (``max_draws``)."""
DEFAULT_SAMPLE_FILTERS: tuple[str, ...] = ("grounded", "joint_limits")
"""Filters every free sampling request runs unless ``default_filters`` is false: the robot stands
on the floor and stays inside its joint limits (issue 15; ``services.prior.filters.registry``)."""
MAX_LOSS_POINTS = 200
"""Most ``[step, loss]`` points in a training status (the curve is subsampled to fit a report plot)."""

KeypointName = Literal[FEATURE_KEYPOINT_NAMES]  # type: ignore[valid-type]
"""One of the 22 feature keypoints (``protos.embodiment.FEATURE_KEYPOINT_NAMES``)."""
GuidanceName = Literal["fast", "omnicontrol"]
"""Guidance presets (``services.prior.sampling.guidance.PRESETS``; a test keeps the two in step)."""
ReturnField = Literal["trajectory", "keypoints", "features"]
"""What a sample answer carries besides its errors and verdicts."""
TrainPresetName = Literal["demo", "paper", "tiny"]
"""Training presets (``services.prior.training.loop.TRAIN_PRESETS``; a test keeps the two in step)."""

MAX_POSITION_M = 100.0
"""Largest constraint coordinate, m, in the start frame: ten seconds (the longest clip) at a
sprint of 10 m/s; anything farther is out of reach."""
Finite = FiniteFloat
Coordinate = Annotated[float, Field(allow_inf_nan=False, ge=-MAX_POSITION_M, le=MAX_POSITION_M)]
"""One coordinate of a constraint position, m (finite, within :data:`MAX_POSITION_M`)."""
Xyz = tuple[Coordinate, Coordinate, Coordinate]
Frame = Annotated[int, Field(ge=0, lt=MAX_FRAMES)]
"""A frame index of the longest clip (200 frames at 20 fps)."""
_FROZEN = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
_ID = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$"
"""Artifact and job ids (``services.common.artifacts.ARTIFACT_ID_PATTERN``)."""


def num_frames_of(length_s: float) -> int:
    """Frames of a clip of ``length_s`` seconds at 20 fps (at least 2)."""
    return max(2, round(length_s * FEATURE_FPS))


class ConstraintSpec(BaseModel):
    """One keypoint held at positions over frames (start frame, m)."""

    model_config = _FROZEN

    keypoint: KeypointName
    """Feature keypoint name, e.g. ``right_wrist``."""
    frames: list[Frame] | None = Field(default=None, min_length=1, max_length=MAX_FRAMES)
    """Frame indices (20 fps); give either ``frames`` or ``frame_range``. They must also lie inside
    the requested clip (checked against ``length_s``: 422 naming the constraint's ``frames``)."""
    frame_range: tuple[Frame, Frame] | None = None
    """``[first, last]`` frames, both included."""
    xyz: Xyz | Annotated[list[Xyz], Field(min_length=1, max_length=MAX_FRAMES)] = Field(
        union_mode="left_to_right"
    )
    """One position for every frame, or one per frame."""
    space: Literal["start"] = "start"
    """Frame of the positions: the clip's start frame (the only one supported)."""

    @model_validator(mode="after")
    def _frames_and_positions(self) -> ConstraintSpec:
        if (self.frames is None) == (self.frame_range is None):
            raise ValueError("give exactly one of frames or frame_range")
        if self.frame_range is not None and self.frame_range[1] < self.frame_range[0]:
            raise ValueError(f"frame_range {list(self.frame_range)} is empty (last < first)")
        n = len(self.frame_list)
        if isinstance(self.xyz, list) and len(self.xyz) not in (1, n):
            raise ValueError(f"xyz: give one position or {n} (one per frame), got {len(self.xyz)}")
        return self

    @property
    def frame_list(self) -> tuple[int, ...]:
        """The frames as a tuple."""
        if self.frames is not None:
            return tuple(self.frames)
        assert self.frame_range is not None
        return tuple(range(self.frame_range[0], self.frame_range[1] + 1))

    @property
    def positions(self) -> tuple[tuple[float, float, float], ...]:
        """One position, or one per frame."""
        return (self.xyz,) if isinstance(self.xyz, tuple) else tuple(self.xyz)


class SampleRequest(BaseModel):
    """Body of ``POST /v1/samples``."""

    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True, allow_inf_nan=False)

    text: str = Field(min_length=1, max_length=512)
    """Text prompt (not blank)."""
    length_s: Finite = Field(default=6.0, gt=0.0, le=MAX_LENGTH_S)
    """Clip length, s (≤ 10: 200 frames at 20 fps)."""
    constraints: list[ConstraintSpec] = Field(default_factory=list, max_length=MAX_CONSTRAINTS)
    """Spatio-temporal prompts; frames must lie inside the clip."""
    num_samples: int = Field(default=1, ge=1, le=MAX_SAMPLES_PER_REQUEST)
    """Samples to draw."""
    seed: int = Field(default=0, ge=0, le=2**63 - 1)
    """Sample j of this request draws its noise from a generator seeded by (seed, j), whatever else
    shares its forward pass."""
    guidance: GuidanceName = "fast"
    """Sampling / guidance preset."""
    model: str | None = Field(default=None, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
    """Registered model id (``GET /v1/models``); the server's default when omitted."""
    filters: list[FilterSpec] = Field(default_factory=list, max_length=16)
    """Filters to judge each trajectory by (those that need no task instance: ``grounded``,
    ``root_height``, ``foot_slip``, ``foot_stability``, ``root_yaw``, ``joint_limits``,
    ``joint_velocity``), besides the default ones."""
    default_filters: bool = True
    """Also run :data:`DEFAULT_SAMPLE_FILTERS` (those not named in ``filters``). Set false for
    motions that leave the floor on purpose (a jump); a filter named in ``filters`` takes its
    parameters from there (e.g. ``{"name": "grounded", "params": {"min_share": 0.5}}``)."""
    max_draws: int | None = Field(default=None, ge=1, le=MAX_DRAWS_PER_REQUEST)
    """Most samples to draw so that ``num_samples`` pass the filters (rejected ones are replaced
    by new draws); None: ``num_samples`` (no replacement, the answer says how many were rejected).
    Must be at least ``num_samples``."""
    return_: list[ReturnField] = Field(default=["trajectory", "keypoints"], alias="return", max_length=3)
    """What to send back per sample. F_post runs when ``trajectory`` is asked for or any filter
    (default ones included) is to run; with neither, the robot constraint error is None."""

    @field_validator("text")
    @classmethod
    def _not_blank(cls, v: str) -> str:
        if not v.strip():
            raise ValueError("must not be blank")
        return v

    @field_validator("max_draws")
    @classmethod
    def _draws(cls, v: int | None, info: ValidationInfo) -> int | None:
        n = info.data.get("num_samples")
        if v is not None and n is not None and v < n:
            raise ValueError(f"must be at least num_samples ({n}), got {v}")
        return v

    @property
    def num_frames(self) -> int:
        """Clip length in frames."""
        return num_frames_of(self.length_s)

    @property
    def draw_budget(self) -> int:
        """Most samples to draw (``max_draws``, or ``num_samples``)."""
        return self.max_draws or self.num_samples


class TrajectoryArrays(BaseModel):
    """A RobotTrajectory (``protos.trajectory``, schema ``dreamctl.robot_trajectory/1``) as JSON arrays."""

    fps: float
    """Frame rate, Hz."""
    joint_names: list[str]
    """The 29 G1 joints in Menagerie order."""
    root_pos: list[list[float]]
    """(T, 3) pelvis position, m, start frame."""
    root_quat: list[list[float]]
    """(T, 4) pelvis orientation, w x y z."""
    joint_pos: list[list[float]]
    """(T, 29) joint angles, rad."""
    hand_state: list[list[float]] | None = None
    """(T, 2) left, right; 1 = closed."""
    text: str = ""
    """Prompt."""


class ConstraintError(BaseModel):
    """How far one constraint's keypoint ended up from its targets."""

    index: int
    """Index into the request's ``constraints``."""
    keypoint: str
    """Constrained keypoint."""
    frame: str
    """The G1 frame measured for it (``protos.embodiment.FEATURE_KEYPOINTS``, e.g.
    ``right_wrist_yaw_link``)."""
    mean_m: float | None
    """Mean distance over its frames, m, on the robot trajectory (forward kinematics of
    ``root_pos``, ``root_quat``, ``joint_pos``); None when no trajectory was made."""
    max_m: float | None
    """Largest such distance, m."""
    decoded_mean_m: float
    """Mean distance of the decoded keypoint of the generated features (before F_post), m."""
    decoded_max_m: float
    """Largest such distance, m."""


class FilterResult(BaseModel):
    """One filter's verdict (``services.prior.filters.registry.FilterVerdict``)."""

    name: str
    passed: bool
    value: float | None
    threshold: float | None
    reason: str


class SampleResult(BaseModel):
    """One generated sample."""

    index: int
    """Row in the request, 0..num_samples-1."""
    constraint_error_m: float | None
    """Mean L2 over every constrained entry, m (OmniControl's Avg. err), measured on the robot
    trajectory (forward kinematics); 0 when unconstrained, None when no trajectory was made."""
    decoded_constraint_error_m: float
    """The same on the decoded keypoints of the generated features (before F_post): what the
    diffusion guidance reached, not what the robot does."""
    constraint_errors: list[ConstraintError]
    """Per constraint (robot and decoded)."""
    f_post_error_m: float | None = None
    """Mean distance between the G1's keypoints after F_post and the decoded ones, m (F_post also
    moves the clip onto the floor and onto the constraints, so this is not a tracking failure)."""
    filters: list[FilterResult] = Field(default_factory=list)
    """Verdicts of the filters (requested and default) on the F_post trajectory."""
    kept: bool | None = None
    """Whether every filter passed (None: no filters ran)."""
    rejected_by: list[str] = Field(default_factory=list)
    """Reasons of the filters that failed (``"<name>: <reason>"``), empty when kept."""
    trajectory: TrajectoryArrays | None = None
    """The executable G1 motion, when asked for."""
    keypoints: list[list[list[float]]] | None = None
    """(T, 22, 3) decoded keypoints, start frame, when asked for."""
    features: list[list[float]] | None = None
    """(T, 263) raw features, when asked for."""


class SampleTimings(BaseModel):
    """Where the time of a request went, s."""

    queue_s: float
    """Waiting for its forward pass (batching window included)."""
    sample_s: float
    """The shared diffusion pass (text encoding + denoising)."""
    f_post_s: float
    """F_post of the batch."""
    filters_s: float
    """Filters of this request."""
    total_s: float
    """Arrival to answer."""
    batch_samples: int
    """Samples in the shared forward pass (this request's and others')."""
    batch_requests: int
    """Requests that shared it."""


class SampleResponse(BaseModel):
    """Answer of ``POST /v1/samples``."""

    model: str
    """Model id used."""
    guidance: str
    """Preset used."""
    seed: int
    num_frames: int
    fps: float
    samples: list[SampleResult]
    """Every drawn sample, kept or rejected (``kept``), in draw order."""
    num_accepted: int
    """Samples that passed every filter (all of them when no filters ran), at most ``num_samples``."""
    num_rejected: int
    """Samples a filter rejected."""
    filters: list[str] = Field(default_factory=list)
    """Names of the filters that judged every sample (requested and default)."""
    timings: SampleTimings


class ModelInfo(BaseModel):
    """A registered prior checkpoint."""

    id: str
    """Id used in requests."""
    path: str
    """Checkpoint directory relative to ``DREAMCTL_HOME`` (``checkpoints/<id>``) or to the data
    root holding it; the bare directory name for one elsewhere (never an absolute server path)."""
    default: bool
    """Used when a request names no model."""
    step: int
    """Training step of the checkpoint."""
    text_encoder: str
    config: dict[str, Any]
    """Model architecture (``ModelConfig``)."""


class ModelList(BaseModel):
    """``GET /v1/models``."""

    models: list[ModelInfo]


class TaskInfo(BaseModel):
    """A task template (``services.prior.tasks``)."""

    name: str
    text: str
    """Text prompt (appendix, verbatim)."""
    num_frames: int
    """Default clip length, frames at 20 fps."""
    min_num_frames: int
    """Shortest clip that holds its events."""
    pre_filters: list[FilterSpec]
    filters: list[FilterSpec]
    config: dict[str, Any]
    """Every field of the template (its distributions), JSON."""


class TaskList(BaseModel):
    """``GET /v1/tasks``."""

    tasks: list[TaskInfo]


class CreateBatchRequest(BaseModel):
    """Body of ``POST /v1/batches``: draw task instances until ``count`` pass every filter."""

    model_config = _FROZEN

    task: TaskName
    """Task template name."""
    count: int = Field(ge=1, le=2000)
    """Valid (accepted) trajectories wanted."""
    seed: int = Field(default=0, ge=0, le=2**63 - 1)
    """Round r draws its task instances and noise from (seed, r): reruns give the same batch."""
    model: str | None = Field(default=None, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
    """Registered model id; the server's default when omitted."""
    max_samples: int | None = Field(default=None, ge=1, le=200_000)
    """Sample budget: stop after this many draws even if ``count`` is not reached (default 20 × count)."""
    num_frames: int | None = Field(default=None, ge=2, le=MAX_FRAMES)
    """Clip length; the template's ``num_frames`` when omitted (must be ≥ its ``min_num_frames``)."""
    guidance: GuidanceName = "fast"
    """Sampling / guidance preset."""
    round_size: int = Field(default=8, ge=1, le=64)
    """Samples drawn per forward pass (one round = one stored, atomic unit of work)."""
    filters: list[FilterSpec] | None = Field(default=None, max_length=16)
    """Filters to run after post-optimisation instead of the template's (``GET /v1/tasks``); the
    template's pre-filters always run. None: the template's."""

    @property
    def budget(self) -> int:
        """``max_samples`` or its default."""
        return self.max_samples if self.max_samples is not None else 20 * self.count


class BatchCreated(BaseModel):
    """Answer of ``POST /v1/batches`` (201 new, 200 when the same request already exists)."""

    id: str
    """Batch id: the task and a hash of the request, so the same request is the same batch."""
    status: str
    """Job status."""
    created: bool
    """False when the batch already existed."""


class BatchStatus(BaseModel):
    """``GET /v1/batches/{id}``."""

    id: str
    task: str
    status: Literal["queued", "running", "succeeded", "failed", "dead", "cancelled"]
    """Job status (``protos.jobs.JobStatus``); ``succeeded`` means the artifact is committed."""
    model: str
    request: CreateBatchRequest
    count: int
    """Wanted."""
    accepted: int
    """Accepted so far (capped at ``count`` once finished)."""
    sampled: int
    """Samples drawn so far."""
    budget: int
    """Sample budget."""
    rounds: int
    """Rounds stored."""
    acceptance_rate: float | None
    """accepted / sampled over the rounds stored (None before the first)."""
    rejections: dict[str, int]
    """Per filter: clips that failed it (a clip failing two filters counts in both)."""
    measured: dict[str, dict[str, float]] = Field(default_factory=dict)
    """Per filter: ``n``, ``min``, ``median``, ``max`` of the value it measured on the clips it judged
    (why a filter rejects: compare with its threshold in ``GET /v1/tasks``)."""
    complete: bool
    """Finished with ``count`` accepted trajectories (False: budget ran out first, or not finished)."""
    progress: float
    error: str | None = None
    created_at: datetime | None = None
    finished_at: datetime | None = None


class BatchTrajectory(BaseModel):
    """One accepted trajectory of a batch."""

    index: int
    """0..accepted-1, stable."""
    trajectory: TrajectoryArrays
    instance: dict[str, Any]
    """The ``protos.tasks.TaskInstance`` it was sampled for (scene, targets, hand schedule)."""
    filters: list[FilterResult]
    """Verdicts (all passed)."""


class TrajectoryPage(BaseModel):
    """``GET /v1/batches/{id}/trajectories``."""

    batch: str
    offset: int
    limit: int
    total: int
    next_offset: int | None
    """Offset of the next page, None at the end."""
    items: list[BatchTrajectory]


def batch_item_trajectory(item: dict[str, Any], where: str) -> RobotTrajectory:
    """A ``BatchTrajectory`` JSON item as a RobotTrajectory (instance in ``meta["task"]``).

    Raises:
        InvalidInput: A missing or malformed field (``where`` names the item).
    """
    try:
        arrays = item["trajectory"]
        hands = arrays.get("hand_state")
        return RobotTrajectory(
            fps=float(arrays["fps"]),
            joint_names=tuple(arrays.get("joint_names") or JOINT_NAMES),
            root_pos=np.asarray(arrays["root_pos"], dtype=np.float64),
            root_quat=np.asarray(arrays["root_quat"], dtype=np.float64),
            joint_pos=np.asarray(arrays["joint_pos"], dtype=np.float64),
            hand_state=None if hands is None else np.asarray(hands, dtype=np.float64),
            text=str(arrays.get("text", "")),
            source=f"prior batch item {item.get('index')}",
            meta={"task": item.get("instance"), "filters": item.get("filters", [])},
        )
    except (KeyError, TypeError, AttributeError) as exc:
        raise InvalidInput(where, f"malformed batch item ({type(exc).__name__}: {exc})") from None


class PageInfo(BaseModel):
    """The paging fields of a :class:`TrajectoryPage` (the ``page`` entry of an npz page)."""

    batch: str
    offset: int = Field(ge=0)
    limit: int = Field(ge=1)
    total: int = Field(ge=0)
    next_offset: int | None = Field(default=None, ge=0)


def encode_page_npz(page: PageInfo, rows: list[tuple[int, RobotTrajectory]]) -> bytes:
    """A ``/v1/batches/{id}/trajectories`` page as one npz (:data:`PAGE_NPZ_SCHEMA`, module doc).

    Args:
        page: Its paging fields.
        rows: ``(index, trajectory)`` pairs, one clip length; each trajectory's task instance in
            ``meta["task"]`` and its filter verdicts in ``meta["filters"]``.
    """
    import io
    import json

    ts = [t for _, t in rows]
    T = ts[0].num_frames if ts else 0
    J = len(JOINT_NAMES)
    items = [
        {"index": i, "instance": t.meta.get("task", {}), "filters": t.meta.get("filters", [])}
        for i, t in rows
    ]
    arrays = {
        "schema": np.array(PAGE_NPZ_SCHEMA),
        "fps": np.array(FEATURE_FPS),
        "joint_names": np.array(JOINT_NAMES),
        "index": np.array([i for i, _ in rows], dtype=np.int64),
        "root_pos": np.stack([t.root_pos for t in ts]) if ts else np.zeros((0, T, 3)),
        "root_quat": np.stack([t.root_quat for t in ts]) if ts else np.zeros((0, T, 4)),
        "joint_pos": np.stack([t.joint_pos for t in ts]) if ts else np.zeros((0, T, J)),
        "hand_state": np.stack([t.hand_state if t.hand_state is not None else np.zeros((T, 2)) for t in ts])
        if ts
        else np.zeros((0, T, 2)),
        "items": np.array(json.dumps(items)),
        "page": np.array(page.model_dump_json()),
    }
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()


def decode_page_npz(data: bytes, where: str = "page") -> tuple[PageInfo, list[RobotTrajectory]]:
    """The inverse of :func:`encode_page_npz` (no pickle: ``allow_pickle=False``).

    Returns:
        ``(page, trajectories)``; each trajectory carries ``meta["task"]`` and ``meta["filters"]``
        and ``source`` "prior batch item <index>".

    Raises:
        InvalidInput: not such a page (``where`` names it), or a malformed entry.
    """
    import io
    import json
    import zipfile

    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            if str(z["schema"]) != PAGE_NPZ_SCHEMA:
                raise InvalidInput(where, f"not a {PAGE_NPZ_SCHEMA} page (schema {str(z['schema'])!r})")
            page = PageInfo.model_validate_json(str(z["page"]))
            items = json.loads(str(z["items"]))
            fps, names = float(z["fps"]), tuple(str(n) for n in z["joint_names"])
            arrays = {
                k: np.asarray(z[k], dtype=np.float64)
                for k in ("root_pos", "root_quat", "joint_pos", "hand_state")
            }
    except InvalidInput:
        raise
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise InvalidInput(where, f"malformed npz page ({type(exc).__name__}: {exc})") from None
    if len(items) != len(arrays["root_pos"]):
        raise InvalidInput(where, f"{len(items)} items for {len(arrays['root_pos'])} trajectories")
    out = []
    for k, item in enumerate(items):
        try:
            out.append(
                RobotTrajectory(
                    fps=fps,
                    joint_names=names,
                    root_pos=arrays["root_pos"][k],
                    root_quat=arrays["root_quat"][k],
                    joint_pos=arrays["joint_pos"][k],
                    hand_state=arrays["hand_state"][k],
                    source=f"prior batch item {item['index']}",
                    meta={"task": item.get("instance"), "filters": item.get("filters", [])},
                )
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInput(
                f"{where}.items.{k}", f"malformed batch item ({type(exc).__name__}: {exc})"
            ) from None
    return page, out


class PriorTrainRequest(BaseModel):
    """Body of ``POST /v1/trainings``: train a new prior on a robot-space dataset.

    Example: ``{"dataset": "demo", "model": "demo-prior", "preset": "demo"}``.
    """

    model_config = _FROZEN

    dataset: str = Field(pattern=_ID)
    """Robot-space dataset id: ``<home>/datasets/<id>/`` as the retarget service builds it (its
    ``train`` split is used; the dataset must exist: 422 naming ``body.dataset`` otherwise)."""
    model: str = Field(pattern=_ID)
    """Id of the checkpoint to create, ``<home>/checkpoints/<model>/`` (must not exist yet); the
    ``model`` of later sampling and batch requests."""
    preset: TrainPresetName = "demo"
    """Training preset: model size and optimiser settings (``demo``: a 2-core CPU in ≤ 15 min;
    ``paper``: the paper's model, for a GPU; ``tiny``: tests)."""
    steps: int | None = Field(default=None, ge=1, le=1_000_000)
    """Optimiser steps (None: the preset's)."""
    batch_size: int | None = Field(default=None, ge=1, le=1024)
    """Clips per batch (None: the preset's)."""
    checkpoint_every: int | None = Field(default=None, ge=1, le=1_000_000)
    """Steps between saved checkpoints, where a re-claimed job resumes (None: the preset's; the
    worker also saves every ``DREAMCTL_PRIOR_TRAIN_SAVE_EVERY_S`` seconds)."""
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    """Seeds data order, noise, hints and dropout."""
    job_id: str | None = Field(default=None, pattern=_ID)
    """Idempotency key (default: the ``model`` id): the same request again returns the existing job."""


class PriorTrainStatus(BaseModel):
    """``GET /v1/trainings/{id}`` (also the answer of ``POST`` and ``DELETE``)."""

    id: str
    """Job id."""
    status: JobStatus
    """Queue status; ``succeeded`` means the checkpoint ``<home>/checkpoints/<model>/`` is committed."""
    model: str
    """Checkpoint id being created."""
    dataset: str
    """Dataset id trained on."""
    preset: str
    """Training preset."""
    step: int = 0
    """Last optimiser step reported (it continues, not restarts, when a re-claimed job resumes)."""
    steps: int
    """Optimiser steps in all."""
    batch_size: int
    """Clips per batch."""
    loss: float | None = None
    """Latest training loss (mean since the previous report), None before the first."""
    losses: list[tuple[int, float]] = Field(default_factory=list, max_length=MAX_LOSS_POINTS)
    """``[step, loss]`` pairs, in step order, subsampled to at most :data:`MAX_LOSS_POINTS` (the
    latest always included)."""
    metrics: dict[str, float] = Field(default_factory=dict)
    """Summary of a finished training (``loss_first``, ``loss_last``, ``steps_per_s``); empty before."""
    progress: float = Field(default=0.0, ge=0.0, le=1.0)
    """Fraction done."""
    attempts: int = 0
    """Worker attempts so far (a re-claimed job resumes from its last saved checkpoint)."""
    message: str = ""
    """Latest progress message."""
    error: str | None = None
    """Last error (a bad dataset fails the job with the reason)."""
    elapsed_s: float = 0.0
    """Training time so far, s, summed over attempts."""
    created_at: datetime | None = None
    """When the job was submitted."""
    finished_at: datetime | None = None
    """When it reached a final status."""
