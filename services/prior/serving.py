"""Synchronous sampling for the prior server: validate a request, run a shared batch, shape answers.

Nothing here knows about HTTP. ``prepare`` turns a :class:`protos.api_prior.SampleRequest` into
dense hints, per-row seeds and filters (``InvalidInput`` naming the body field on bad input);
``run_batch`` draws every row of several prepared requests in one forward pass per diffusion step
(same model, preset and length) and F_post's the rows that want trajectories; ``answer`` and
``answer_npz`` shape one request's share of a batch.
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from protos.api_prior import (
    NPZ_MEDIA_TYPE,
    SAMPLES_NPZ_SCHEMA,
    ConstraintError,
    FilterResult,
    SampleRequest,
    SampleResponse,
    SampleResult,
    SampleTimings,
    TrajectoryArrays,
)
from protos.embodiment import FEATURE_KEYPOINT_NAMES, JOINT_NAMES
from protos.errors import InvalidInput
from protos.motion import FEATURE_FPS
from protos.trajectory import RobotTrajectory
from services.prior.filters import Filter, FilterContext, FilterVerdict, all_passed
from services.prior.guidance import PRESETS, Constraint, GuidancePreset, dense_hints
from services.prior.pipeline import PriorPipeline

__all__ = [
    "NEEDS_INSTANCE",
    "NPZ_MEDIA_TYPE",
    "BatchKey",
    "BatchOutcome",
    "Prepared",
    "answer",
    "answer_npz",
    "filter_result",
    "prepare",
    "row_seed",
    "run_batch",
    "trajectory_arrays",
]

NEEDS_INSTANCE = frozenset({"target_error", "obstacle_clearance", "wrist_orientation"})
"""Filters that judge against a task instance (its targets, scene or grasp orientations); a bare
sampling request has none, so they are refused there (batches of a task run them)."""


def row_seed(seed: int, *path: int) -> int:
    """A 63-bit seed derived from ``seed`` and a path (sample index, round, …): stable everywhere."""
    state = np.random.SeedSequence([seed, *path]).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & (2**63 - 1)


@dataclass(frozen=True)
class BatchKey:
    """Requests with equal keys may share a forward pass."""

    model: str
    preset: str
    num_frames: int
    guided: bool
    """Constrained requests run the realism branch; unconstrained ones do not, so they never mix."""


@dataclass
class Prepared:
    """A validated request, ready to batch."""

    request: SampleRequest
    model: str
    preset: GuidancePreset
    hint: torch.Tensor
    """(N, 22, 3) targets, start frame."""
    mask: torch.Tensor
    """(N, 22) bool."""
    constraints: tuple[Constraint, ...]
    filters: tuple[Filter, ...]
    arrived: float = field(default_factory=time.perf_counter)

    @property
    def key(self) -> BatchKey:
        """Its batching key."""
        guided = bool(self.mask.any())
        return BatchKey(self.model, self.preset.name, self.request.num_frames, guided)

    @property
    def num_samples(self) -> int:
        """Rows it adds to a batch."""
        return self.request.num_samples

    @property
    def wants_trajectory(self) -> bool:
        """Whether F_post runs for it."""
        return "trajectory" in self.request.return_ or bool(self.filters)


def _filters(specs: Sequence[object]) -> tuple[Filter, ...]:
    out = []
    for i, spec in enumerate(specs):
        name, params = spec.name, spec.params  # type: ignore[attr-defined]
        if name in NEEDS_INSTANCE:
            raise InvalidInput(
                f"body.filters.{i}.name",
                f"{name!r} needs a task instance; use POST /v1/batches for task filters",
            )
        try:
            out.append(Filter(name, params))
        except InvalidInput as exc:
            sub = exc.field.removeprefix("filters.").removeprefix(f"{name}.")
            raise InvalidInput(f"body.filters.{i}.{sub}", exc.reason) from None
    return tuple(out)


def prepare(request: SampleRequest, model: str, max_samples: int) -> Prepared:
    """Validate what the schema cannot (frames inside the clip, filter names and parameters, limits).

    Raises:
        InvalidInput: naming the body field at fault.
    """
    if request.num_samples > max_samples:
        raise InvalidInput(
            "body.num_samples", f"at most {max_samples} per request on this server, got {request.num_samples}"
        )
    n = request.num_frames
    constraints = tuple(Constraint(c.keypoint, c.frame_list, c.positions) for c in request.constraints)
    for i, c in enumerate(constraints):
        bad = [f for f in c.frames if f >= n]
        if bad:
            raise InvalidInput(
                f"body.constraints.{i}.frames",
                f"frame {bad[0]} is outside the clip [0, {n}) at {FEATURE_FPS:g} fps",
            )
    try:
        hint, mask = dense_hints(list(constraints), n)
    except InvalidInput as exc:
        raise InvalidInput(f"body.{exc.field}", exc.reason) from None
    if request.guidance not in PRESETS:
        raise InvalidInput(
            "body.guidance", f"unknown preset {request.guidance!r}; known: {', '.join(PRESETS)}"
        )
    return Prepared(
        request, model, PRESETS[request.guidance], hint, mask, constraints, _filters(request.filters)
    )


@dataclass
class BatchOutcome:
    """One request's share of a shared batch."""

    features: np.ndarray
    """(S, N, 263)."""
    keypoints: np.ndarray
    """(S, N, 22, 3)."""
    control_error_m: np.ndarray
    """(S,)."""
    trajectories: list[RobotTrajectory] | None
    f_post_error_m: np.ndarray | None
    """(S,) mean F_post keypoint error."""
    sample_s: float
    f_post_s: float
    batch_samples: int
    batch_requests: int
    started: float
    """perf_counter when its batch started (queue time = started − arrived)."""


def run_batch(pipe: PriorPipeline, items: Sequence[Prepared]) -> list[BatchOutcome]:
    """Sample every row of ``items`` (one shared key) together, then F_post the rows that want it."""
    from services.prior.postprocess import features_to_trajectories

    started = time.perf_counter()
    key = items[0].key
    if any(p.key != key for p in items):
        raise ValueError("run_batch needs items with one batching key")
    texts = [p.request.text for p in items for _ in range(p.num_samples)]
    hint = torch.cat([p.hint[None].expand(p.num_samples, -1, -1, -1) for p in items])
    mask = torch.cat([p.mask[None].expand(p.num_samples, -1, -1) for p in items])
    gens = [
        torch.Generator().manual_seed(row_seed(p.request.seed, j))
        for p in items
        for j in range(p.num_samples)
    ]
    out = pipe.sample(
        texts,
        key.num_frames,
        items[0].preset,
        hint if key.guided else None,
        mask if key.guided else None,
        gens,
    )
    sample_s = time.perf_counter() - started
    feats, kps, err = out.features.numpy(), out.keypoints.numpy(), out.control_error_m.numpy()
    offsets = np.cumsum([0] + [p.num_samples for p in items])
    rows = [r for i, p in enumerate(items) if p.wants_trajectory for r in range(offsets[i], offsets[i + 1])]
    t0 = time.perf_counter()
    trajs: dict[int, RobotTrajectory] = {}
    post_err: dict[int, float] = {}
    if rows:
        solved, e = features_to_trajectories(feats[rows], kps[rows], [texts[r] for r in rows])
        trajs = dict(zip(rows, solved, strict=True))
        post_err = {r: float(e[k].mean()) for k, r in enumerate(rows)}
    f_post_s = time.perf_counter() - t0
    outcomes = []
    for i, p in enumerate(items):
        sl = range(offsets[i], offsets[i + 1])
        outcomes.append(
            BatchOutcome(
                features=feats[sl.start : sl.stop],
                keypoints=kps[sl.start : sl.stop],
                control_error_m=err[sl.start : sl.stop],
                trajectories=[trajs[r] for r in sl] if p.wants_trajectory else None,
                f_post_error_m=np.array([post_err[r] for r in sl]) if p.wants_trajectory else None,
                sample_s=sample_s,
                f_post_s=f_post_s,
                batch_samples=len(texts),
                batch_requests=len(items),
                started=started,
            )
        )
    return outcomes


def trajectory_arrays(traj: RobotTrajectory) -> TrajectoryArrays:
    """A RobotTrajectory as JSON arrays."""
    return TrajectoryArrays(
        fps=traj.fps,
        joint_names=list(traj.joint_names),
        root_pos=traj.root_pos.tolist(),
        root_quat=traj.root_quat.tolist(),
        joint_pos=traj.joint_pos.tolist(),
        hand_state=None if traj.hand_state is None else traj.hand_state.tolist(),
        text=traj.text,
    )


def filter_result(v: FilterVerdict) -> FilterResult:
    """Wire form of a verdict (non-finite values become None)."""

    def fin(x: float | None) -> float | None:
        return None if x is None or not np.isfinite(x) else float(x)

    return FilterResult(
        name=v.name, passed=v.passed, value=fin(v.value), threshold=fin(v.threshold), reason=v.reason
    )


def _constraint_errors(keypoints: np.ndarray, constraints: Sequence[Constraint]) -> list[ConstraintError]:
    out = []
    for i, c in enumerate(constraints):
        k = FEATURE_KEYPOINT_NAMES.index(c.keypoint)
        target = np.broadcast_to(np.asarray(c.xyz, np.float64), (len(c.frames), 3))
        d = np.linalg.norm(keypoints[list(c.frames), k] - target, axis=-1)
        out.append(
            ConstraintError(index=i, keypoint=c.keypoint, mean_m=float(d.mean()), max_m=float(d.max()))
        )
    return out


def answer(prepared: Prepared, outcome: BatchOutcome) -> SampleResponse:
    """The JSON answer of one request (filters run here, on its own trajectories)."""
    req = prepared.request
    t0 = time.perf_counter()
    results = []
    for j in range(req.num_samples):
        verdicts: list[FilterVerdict] = []
        traj = outcome.trajectories[j] if outcome.trajectories is not None else None
        if prepared.filters and traj is not None:
            ctx = FilterContext(traj)
            verdicts = [f(ctx) for f in prepared.filters]
        results.append(
            SampleResult(
                index=j,
                constraint_error_m=float(outcome.control_error_m[j]),
                constraint_errors=_constraint_errors(outcome.keypoints[j], prepared.constraints),
                f_post_error_m=None if outcome.f_post_error_m is None else float(outcome.f_post_error_m[j]),
                filters=[filter_result(v) for v in verdicts],
                kept=all_passed(verdicts) if verdicts else None,
                trajectory=trajectory_arrays(traj)
                if traj is not None and "trajectory" in req.return_
                else None,
                keypoints=outcome.keypoints[j].tolist() if "keypoints" in req.return_ else None,
                features=outcome.features[j].tolist() if "features" in req.return_ else None,
            )
        )
    now = time.perf_counter()
    timings = SampleTimings(
        queue_s=max(0.0, outcome.started - prepared.arrived),
        sample_s=outcome.sample_s,
        f_post_s=outcome.f_post_s,
        filters_s=now - t0,
        total_s=now - prepared.arrived,
        batch_samples=outcome.batch_samples,
        batch_requests=outcome.batch_requests,
    )
    return SampleResponse(
        model=prepared.model,
        guidance=prepared.preset.name,
        seed=req.seed,
        num_frames=req.num_frames,
        fps=FEATURE_FPS,
        samples=results,
        timings=timings,
    )


def answer_npz(prepared: Prepared, outcome: BatchOutcome, response: SampleResponse) -> bytes:
    """The ``.npz`` answer (layout in ``protos.api_prior``)."""
    req = prepared.request
    summary = response.model_copy(
        update={
            "samples": [
                s.model_copy(update={"trajectory": None, "keypoints": None, "features": None})
                for s in response.samples
            ]
        }
    )
    arrays: dict[str, np.ndarray] = {
        "schema": np.array(SAMPLES_NPZ_SCHEMA),
        "fps": np.array(FEATURE_FPS),
        "joint_names": np.array(JOINT_NAMES),
        "constraint_error_m": outcome.control_error_m.astype(np.float64),
        "summary": np.array(json.dumps(summary.model_dump(mode="json"))),
    }
    if outcome.trajectories is not None and "trajectory" in req.return_:
        ts = outcome.trajectories
        arrays["root_pos"] = np.stack([t.root_pos for t in ts])
        arrays["root_quat"] = np.stack([t.root_quat for t in ts])
        arrays["joint_pos"] = np.stack([t.joint_pos for t in ts])
    if "keypoints" in req.return_:
        arrays["keypoints"] = outcome.keypoints
    if "features" in req.return_:
        arrays["features"] = outcome.features
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]
    return buf.getvalue()
