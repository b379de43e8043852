"""Synchronous sampling for the prior server: validate a request, run a shared batch, shape answers.

Nothing here knows about HTTP. ``prepare`` turns a :class:`protos.api_prior.SampleRequest` into
dense hints, per-row seeds and filters (``InvalidInput`` naming the body field on bad input);
``run_batch`` draws every row of several prepared requests in one forward pass per diffusion step
(same model, preset and length), F_post's the rows that want trajectories — with each request's
constraints as targets on the robot (``postprocess.features_to_trajectories``) — and judges them:
the constraint error on the robot's forward kinematics and the filters' verdicts;
``Prepared.next_round`` and ``merge_outcomes`` replace rejected draws within ``max_draws``;
``answer`` and ``answer_npz`` shape one request's share. ``serve prior``, ``prior sample`` and the
web page all come through here (issue 15: one code path).
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from protos.api_prior import (
    DEFAULT_SAMPLE_FILTERS,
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
from protos.embodiment import FEATURE_KEYPOINT_NAMES, FEATURE_KEYPOINTS, JOINT_NAMES
from protos.errors import InvalidInput
from protos.motion import FEATURE_FPS
from protos.trajectory import RobotTrajectory
from services.prior.filters.registry import Filter, FilterContext, FilterVerdict, all_passed
from services.prior.sampling.guidance import PRESETS, Constraint, GuidancePreset, dense_hints
from services.prior.sampling.pipeline import PriorPipeline

__all__ = [
    "NEEDS_INSTANCE",
    "NPZ_MEDIA_TYPE",
    "BatchKey",
    "BatchOutcome",
    "Prepared",
    "answer",
    "answer_npz",
    "filter_result",
    "kept_flags",
    "merge_outcomes",
    "next_round",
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
    """Requested and default filters, run on every trajectory."""
    arrived: float = field(default_factory=time.perf_counter)
    row_offset: int = 0
    """Index of this round's first draw within the request (its seeds are (seed, row_offset + j))."""
    rows: int | None = None
    """Draws in this round; None: ``request.num_samples``."""

    def next_round(self, drawn: int, rows: int) -> Prepared:
        """The same request drawing ``rows`` more samples after ``drawn`` (replacing rejected ones)."""
        return replace(self, row_offset=drawn, rows=rows)

    @property
    def key(self) -> BatchKey:
        """Its batching key."""
        guided = bool(self.mask.any())
        return BatchKey(self.model, self.preset.name, self.request.num_frames, guided)

    @property
    def num_samples(self) -> int:
        """Rows it adds to a batch."""
        return self.request.num_samples if self.rows is None else self.rows

    @property
    def stance(self) -> bool:
        """Whether F_post keeps a foot on the floor on every frame.

        True when the default ``grounded`` filter judges the request (it neither opted out nor gave
        ``grounded`` its own parameters).
        """
        named = {f.name for f in self.request.filters}
        return self.request.default_filters and "grounded" not in named

    @property
    def wants_trajectory(self) -> bool:
        """Whether F_post runs for it."""
        return "trajectory" in self.request.return_ or bool(self.filters)


def _filters(specs: Sequence[object], defaults: bool) -> tuple[Filter, ...]:
    out = []
    named = {spec.name for spec in specs}  # type: ignore[attr-defined]
    for name in DEFAULT_SAMPLE_FILTERS if defaults else ():
        if name not in named:
            out.append(Filter(name))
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
        request,
        model,
        PRESETS[request.guidance],
        hint,
        mask,
        constraints,
        _filters(request.filters, request.default_filters),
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
    robot_error_m: np.ndarray | None
    """(S,) mean constraint error on the robot trajectory (FK), 0 when unconstrained."""
    robot_errors: list[list[tuple[float, float]]] | None
    """Per sample, per constraint: (mean, max) distance on the robot trajectory, m."""
    verdicts: list[list[FilterVerdict]] | None
    """Per sample, the filters' verdicts (None: no trajectories)."""
    sample_s: float
    f_post_s: float
    filters_s: float
    """Robot constraint errors and filters of this request."""
    batch_samples: int
    batch_requests: int
    started: float
    """perf_counter when its batch started (queue time = started − arrived)."""


def _robot_errors(
    ctx: FilterContext, constraints: Sequence[Constraint]
) -> tuple[float, list[tuple[float, float]]]:
    """Distances of the constrained keypoints on the robot (MuJoCo FK of the trajectory).

    Returns the mean over every constrained entry, and (mean, max) per constraint.
    """
    per, every = [], []
    for c in constraints:
        pos, _ = ctx.keypoint_poses([c.keypoint])
        target = np.broadcast_to(np.asarray(c.xyz, np.float64), (len(c.frames), 3))
        d = np.linalg.norm(pos[list(c.frames), 0] - target, axis=-1)
        per.append((float(d.mean()), float(d.max())))
        every.append(d)
    return (float(np.concatenate(every).mean()) if every else 0.0), per


def run_batch(pipe: PriorPipeline, items: Sequence[Prepared]) -> list[BatchOutcome]:
    """Sample every row of ``items`` (one shared key) together, then F_post and judge.

    The rows that want trajectories are F_post'ed with their request's constraints, then each
    request's trajectories are measured (robot constraint errors) and filtered.
    """
    from services.prior.sampling.postprocess import features_to_trajectories

    started = time.perf_counter()
    key = items[0].key
    if any(p.key != key for p in items):
        raise ValueError("run_batch needs items with one batching key")
    texts = [p.request.text for p in items for _ in range(p.num_samples)]
    hint = torch.cat([p.hint[None].expand(p.num_samples, -1, -1, -1) for p in items])
    mask = torch.cat([p.mask[None].expand(p.num_samples, -1, -1) for p in items])
    gens = [
        torch.Generator().manual_seed(row_seed(p.request.seed, p.row_offset + j))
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
    stance = [p.stance for p in items for _ in range(p.num_samples)]
    rows = [r for i, p in enumerate(items) if p.wants_trajectory for r in range(offsets[i], offsets[i + 1])]
    t0 = time.perf_counter()
    trajs: dict[int, RobotTrajectory] = {}
    post_err: dict[int, float] = {}
    if rows:
        solved, e = features_to_trajectories(
            feats[rows],
            kps[rows],
            [texts[r] for r in rows],
            hint=hint.numpy()[rows],
            hint_mask=mask.numpy()[rows],
            stance=[stance[r] for r in rows],
        )
        trajs = dict(zip(rows, solved, strict=True))
        post_err = {r: float(e[k].mean()) for k, r in enumerate(rows)}
    f_post_s = time.perf_counter() - t0
    outcomes = []
    for i, p in enumerate(items):
        sl = range(offsets[i], offsets[i + 1])
        t1 = time.perf_counter()
        robot: list[tuple[float, list[tuple[float, float]]]] = []
        verdicts: list[list[FilterVerdict]] = []
        if p.wants_trajectory:
            for r in sl:
                ctx = FilterContext(trajs[r])
                robot.append(_robot_errors(ctx, p.constraints))
                verdicts.append([f(ctx) for f in p.filters])
        outcomes.append(
            BatchOutcome(
                features=feats[sl.start : sl.stop],
                keypoints=kps[sl.start : sl.stop],
                control_error_m=err[sl.start : sl.stop],
                trajectories=[trajs[r] for r in sl] if p.wants_trajectory else None,
                f_post_error_m=np.array([post_err[r] for r in sl]) if p.wants_trajectory else None,
                robot_error_m=np.array([m for m, _ in robot]) if p.wants_trajectory else None,
                robot_errors=[per for _, per in robot] if p.wants_trajectory else None,
                verdicts=verdicts if p.wants_trajectory else None,
                sample_s=sample_s,
                f_post_s=f_post_s,
                filters_s=time.perf_counter() - t1,
                batch_samples=len(texts),
                batch_requests=len(items),
                started=started,
            )
        )
    return outcomes


def kept_flags(outcome: BatchOutcome) -> list[bool]:
    """Per sample, whether every filter passed (True when no filters ran)."""
    if outcome.verdicts is None:
        return [True] * len(outcome.features)
    return [all_passed(v) for v in outcome.verdicts]


def next_round(prepared: Prepared, rounds: Sequence[BatchOutcome]) -> Prepared | None:
    """The next draw of a request given its rounds so far, or None when it is done.

    Done means ``num_samples`` kept (every sample counts as kept when no filters ran) or
    ``request.draw_budget`` samples drawn; a later round draws only the missing samples.
    """
    if not rounds:
        return prepared
    req = prepared.request
    drawn = sum(len(o.features) for o in rounds)
    accepted = sum(sum(kept_flags(o)) for o in rounds)
    if accepted >= req.num_samples or drawn >= req.draw_budget:
        return None
    return prepared.next_round(drawn, min(req.num_samples - accepted, req.draw_budget - drawn))


def merge_outcomes(outcomes: Sequence[BatchOutcome]) -> BatchOutcome:
    """Rounds of one request (``Prepared.next_round``) as one outcome, draws in order; times add up."""
    if len(outcomes) == 1:
        return outcomes[0]
    first = outcomes[0]

    def cat(name: str) -> np.ndarray | None:
        parts = [getattr(o, name) for o in outcomes]
        return None if parts[0] is None else np.concatenate(parts)

    def join(name: str) -> list | None:  # type: ignore[type-arg]
        parts = [getattr(o, name) for o in outcomes]
        return None if parts[0] is None else [x for p in parts for x in p]

    return BatchOutcome(
        features=np.concatenate([o.features for o in outcomes]),
        keypoints=np.concatenate([o.keypoints for o in outcomes]),
        control_error_m=np.concatenate([o.control_error_m for o in outcomes]),
        trajectories=join("trajectories"),
        f_post_error_m=cat("f_post_error_m"),
        robot_error_m=cat("robot_error_m"),
        robot_errors=join("robot_errors"),
        verdicts=join("verdicts"),
        sample_s=sum(o.sample_s for o in outcomes),
        f_post_s=sum(o.f_post_s for o in outcomes),
        filters_s=sum(o.filters_s for o in outcomes),
        batch_samples=max(o.batch_samples for o in outcomes),
        batch_requests=max(o.batch_requests for o in outcomes),
        started=first.started,
    )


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


_KEYPOINT_FRAME = dict(FEATURE_KEYPOINTS)


def _constraint_errors(
    keypoints: np.ndarray, constraints: Sequence[Constraint], robot: list[tuple[float, float]] | None
) -> list[ConstraintError]:
    out = []
    for i, c in enumerate(constraints):
        k = FEATURE_KEYPOINT_NAMES.index(c.keypoint)
        target = np.broadcast_to(np.asarray(c.xyz, np.float64), (len(c.frames), 3))
        d = np.linalg.norm(keypoints[list(c.frames), k] - target, axis=-1)
        out.append(
            ConstraintError(
                index=i,
                keypoint=c.keypoint,
                frame=_KEYPOINT_FRAME[c.keypoint],
                mean_m=None if robot is None else robot[i][0],
                max_m=None if robot is None else robot[i][1],
                decoded_mean_m=float(d.mean()),
                decoded_max_m=float(d.max()),
            )
        )
    return out


def answer(prepared: Prepared, outcome: BatchOutcome) -> SampleResponse:
    """The JSON answer of one request (its filters ran with its batch, in ``run_batch``)."""
    req = prepared.request
    results = []
    for j in range(len(outcome.features)):
        verdicts = outcome.verdicts[j] if outcome.verdicts is not None else []
        traj = outcome.trajectories[j] if outcome.trajectories is not None else None
        results.append(
            SampleResult(
                index=j,
                constraint_error_m=None if outcome.robot_error_m is None else float(outcome.robot_error_m[j]),
                decoded_constraint_error_m=float(outcome.control_error_m[j]),
                constraint_errors=_constraint_errors(
                    outcome.keypoints[j],
                    prepared.constraints,
                    None if outcome.robot_errors is None else outcome.robot_errors[j],
                ),
                f_post_error_m=None if outcome.f_post_error_m is None else float(outcome.f_post_error_m[j]),
                filters=[filter_result(v) for v in verdicts],
                kept=all_passed(verdicts) if verdicts else None,
                rejected_by=[f"{v.name}: {v.reason}" for v in verdicts if not v.passed],
                trajectory=trajectory_arrays(traj)
                if traj is not None and "trajectory" in req.return_
                else None,
                keypoints=outcome.keypoints[j].tolist() if "keypoints" in req.return_ else None,
                features=outcome.features[j].tolist() if "features" in req.return_ else None,
            )
        )
    now = time.perf_counter()
    rejected = sum(1 for r in results if r.kept is False)
    timings = SampleTimings(
        queue_s=max(0.0, outcome.started - prepared.arrived),
        sample_s=outcome.sample_s,
        f_post_s=outcome.f_post_s,
        filters_s=outcome.filters_s,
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
        num_accepted=len(results) - rejected,
        num_rejected=rejected,
        filters=[f.name for f in prepared.filters] if outcome.verdicts is not None else [],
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
        "constraint_error_m": np.full(len(outcome.features), np.nan)
        if outcome.robot_error_m is None
        else outcome.robot_error_m.astype(np.float64),
        "decoded_constraint_error_m": outcome.control_error_m.astype(np.float64),
        "kept": np.array([-1 if s.kept is None else int(s.kept) for s in response.samples]),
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
