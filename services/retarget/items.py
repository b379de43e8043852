"""One source file → G1 clips (read, keyword filter, retarget or convert, measure) → training windows.

``convert_file`` is what ``dreamctl retarget run`` and dataset items share: it reads a file with
its format, drops clips the keyword and length checks reject (before any retargeting work),
retargets the human clips in one ``Retargeter`` call (clip by clip if that call fails, so one bad
clip does not sink its file) or takes robot-native trajectories as they are, and measures them.

``run_item`` is a dataset item: ``convert_file`` → ``processing.process_trajectory`` → a window
pack in the item cache, keyed by the file's SHA-256 and every setting that changes the result
(``item_key``), so re-running a build, or building another dataset from the same files, skips
the work. Metric filters are *not* part of the key: ``summarise`` applies them to the cached
metrics, and finalisation does the same, so changing a threshold only reruns the cheap parts.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import json
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter, ValidationError

from protos.api import non_finite_key
from protos.api_retarget import ClipRejection, FilterOptions, ItemFailure, ProcessingOptions, RejectReason
from protos.errors import InvalidInput
from protos.human import HumanClip
from protos.motion import FEATURE_FPS
from protos.trajectory import RobotTrajectory
from services.common.artifacts import sha256
from services.retarget.config import RetargetConfig
from services.retarget.filters import exclusion_keywords, keyword_rejection, metric_rejections, robot_metrics
from services.retarget.formats import FormatOptions, get_format, read_clips
from services.retarget.processing import Window, feature_rows, process_trajectory
from services.retarget.retargeter import Retargeter
from services.retarget.shards import read_pack_meta, write_pack

__all__ = [
    "CODE_MODULES",
    "ITEM_SCHEMA",
    "ClipResult",
    "ItemSpec",
    "RetargeterPool",
    "code_version",
    "convert_file",
    "item_key",
    "parse_retarget_config",
    "retarget_config_dict",
    "run_item",
    "summarise",
]

logger = logging.getLogger(__name__)

ITEM_SCHEMA = "dreamctl.retarget_item/1"
"""Schema of an item result's ``meta``; part of the cache key."""

CODE_MODULES: tuple[str, ...] = (
    "protos.motion",
    "protos.human",
    "protos.trajectory",
    "services.common.kinematics.costs",
    "services.common.kinematics.retarget",
    "services.common.kinematics.keypoints",
    "services.common.kinematics.robot",
    "services.common.kinematics.solver",
    "services.common.motion_features",
    "services.retarget.config",
    "services.retarget.retargeter",
    "services.retarget.texts",
    "services.retarget.processing",
    "services.retarget.filters",
    "services.retarget.formats",
)
"""Modules whose source is hashed into every item key (``code_version``): an edit to the
retargeter, the solver, the features or a reader makes old item results miss the cache instead
of being silently reused (the whole ``formats`` package counts)."""

_RETARGET = TypeAdapter(RetargetConfig)


@functools.cache
def code_version() -> str:
    """SHA-256 (hex, 16) of the source files of ``CODE_MODULES``, once per process."""
    digest = hashlib.sha256()
    for name in CODE_MODULES:
        origin = Path(str(importlib.import_module(name).__file__))
        files = sorted(origin.parent.glob("*.py")) if origin.name == "__init__.py" else [origin]
        for file in files:
            digest.update(f"{name}:{file.name}\0".encode() + file.read_bytes())
    return digest.hexdigest()[:16]


def retarget_config_dict(config: RetargetConfig) -> dict[str, Any]:
    """A RetargetConfig as a JSON object (recorded in manifests and cache keys)."""
    return _RETARGET.dump_python(config, mode="json")  # type: ignore[no-any-return]


def _merge(base: dict[str, Any], overrides: Mapping[str, Any], where: str) -> dict[str, Any]:
    out = dict(base)
    for key, value in overrides.items():
        if key not in base:
            raise InvalidInput(f"{where}.{key}", f"unknown field; known: {sorted(base)}")
        if isinstance(base[key], dict):
            if not isinstance(value, Mapping):
                raise InvalidInput(f"{where}.{key}", "expected an object")
            value = _merge(base[key], value, f"{where}.{key}")
        out[key] = value
    return out


def parse_retarget_config(
    overrides: Mapping[str, Any] | None, field: str = "options.retarget"
) -> RetargetConfig:
    """The default ``RetargetConfig`` with ``overrides`` applied (nested objects merge field by field).

    Raises:
        InvalidInput: Unknown or ill-typed field, or values the retargeter cannot use (named
            ``<field>.<key>``).
    """
    bad = non_finite_key(dict(overrides or {}))
    if bad is not None:
        raise InvalidInput(f"{field}.{bad}", "must be a finite number")
    merged = _merge(retarget_config_dict(RetargetConfig()), dict(overrides or {}), field)
    try:
        config = _RETARGET.validate_python(merged)
    except ValidationError as exc:
        err = exc.errors()[0]
        raise InvalidInput(".".join([field, *map(str, err["loc"])]), err["msg"]) from None
    checks = [
        ("fps", config.fps > 0, "must be > 0"),
        ("buckets", bool(config.buckets) and min(config.buckets) >= 2, "must be lengths >= 2"),
        ("batch_size", config.batch_size >= 1, "must be >= 1"),
        (
            "window_overlap",
            0 <= config.window_overlap < max(config.buckets or (0,)) // 2,
            "must be in [0, max(buckets) / 2)",
        ),
        ("solver.iterations", config.solver.iterations >= 1, "must be >= 1"),
    ]
    for name, ok, why in checks:
        if not ok:
            raise InvalidInput(f"{field}.{name}", why)
    return config


class RetargeterPool:
    """One shared ``Retargeter`` per configuration in a process (compiled solvers are reused)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pool: dict[str, Retargeter] = {}

    def get(self, config: RetargetConfig) -> Retargeter:
        """The process's retargeter for ``config`` (created on first use)."""
        key = json.dumps(retarget_config_dict(config), sort_keys=True)
        with self._lock:
            if key not in self._pool:
                self._pool[key] = Retargeter(config)
            return self._pool[key]


@dataclass(frozen=True)
class ItemSpec:
    """One source file to process."""

    source_id: str
    """``<format>:<path relative to its data root>``; clip ids start with it."""
    format: str
    """Registered format name."""
    path: Path
    """The file."""
    options: FormatOptions = field(default_factory=FormatOptions)
    """Reader options."""
    weight: float = 1.0
    """Sampling weight of its windows."""


@dataclass(frozen=True)
class ClipResult:
    """What became of one clip of a file: a trajectory with metrics, a rejection, or an error."""

    name: str
    """Clip name (unique within the file)."""
    trajectory: RobotTrajectory | None = None
    """The G1 clip (retargeted, or converted), when it got that far."""
    metrics: dict[str, Any] | None = None
    """Its metrics (``filters`` module doc)."""
    rejections: tuple[RejectReason, ...] = ()
    """Pre-retargeting rejections (keywords, too short)."""
    error: ItemFailure | None = None
    """Why it failed."""
    source: HumanClip | None = None
    """The human clip it was retargeted from (None for robot-native formats)."""


def _names(base: str, count: int) -> list[str]:
    return [base] if count == 1 else [f"{base}_{k}" for k in range(count)]


def _too_short(duration_s: float, min_frames: int) -> RejectReason | None:
    rows = feature_rows(duration_s)
    if rows >= min_frames:
        return None
    return RejectReason(
        filter="too_short",
        value=float(rows),
        threshold=float(min_frames),
        message=f"{rows} feature rows at {FEATURE_FPS:g} fps ({duration_s:.2f} s); need {min_frames}",
    )


def _retarget(retargeter: Retargeter, clips: Sequence[HumanClip], spec: ItemSpec) -> list[ClipResult]:
    try:
        results = retargeter.retarget(clips)
    except (InvalidInput, FloatingPointError) as exc:
        if len(clips) == 1:
            field = exc.field if isinstance(exc, InvalidInput) else None
            return [
                ClipResult(
                    clips[0].name,
                    error=ItemFailure(
                        source_id=spec.source_id, clip=clips[0].name, field=field, reason=str(exc)
                    ),
                )
            ]
        return [r for c in clips for r in _retarget(retargeter, [c], spec)]
    return [ClipResult(r.name, r.trajectory, r.metrics.as_dict()) for r in results]


def convert_file(
    spec: ItemSpec,
    retargeter: Callable[[], Retargeter],
    filters: FilterOptions | None = None,
    min_frames: int = 1,
) -> list[ClipResult]:
    """Read one file and turn each of its clips into a measured G1 trajectory (module doc).

    Args:
        spec: The file.
        retargeter: Returns the shared retargeter (called only for human formats).
        filters: Keyword filter applied before retargeting; None applies none.
        min_frames: Clips with fewer feature rows at 20 fps are rejected (``too_short``).

    Returns:
        One result per clip, in file order.

    Raises:
        InvalidInput: The file cannot be read (corrupt, empty, NaN, wrong layout).
    """
    kind = get_format(spec.format).kind
    clips: list[HumanClip | RobotTrajectory] = list(read_clips(spec.format, spec.path, spec.options))
    names = _names(spec.path.stem, len(clips))
    meta = {"source_path": str(spec.path), "format": spec.format, "source_id": spec.source_id}
    results: list[ClipResult | None] = [None] * len(clips)
    todo: list[tuple[int, HumanClip]] = []
    for k, clip in enumerate(clips):
        name = clip.name if isinstance(clip, HumanClip) else names[k]
        found = keyword_rejection(clip, filters, name) if filters is not None else None
        short = _too_short((clip.num_frames - 1) / clip.fps, min_frames)
        rejections = tuple(r for r in (found, short) if r is not None)
        if rejections:
            results[k] = ClipResult(name, rejections=rejections)
        elif isinstance(clip, HumanClip):
            todo.append((k, clip))
        else:
            traj = dataclasses.replace(clip, meta={**clip.meta, **meta, "name": name})
            results[k] = ClipResult(name, traj, robot_metrics(traj))
    if todo and kind == "human":
        done = _retarget(retargeter(), [c for _, c in todo], spec)
        for (k, human), r in zip(todo, done, strict=True):
            if r.trajectory is not None:
                traj = dataclasses.replace(r.trajectory, meta={**r.trajectory.meta, **meta})
                r = dataclasses.replace(r, trajectory=traj)
            results[k] = dataclasses.replace(r, source=human)
    return [r for r in results if r is not None]


def item_key(
    spec: ItemSpec,
    file_sha256: str,
    retarget: RetargetConfig,
    processing: ProcessingOptions,
    filters: FilterOptions,
) -> str:
    """Cache key of an item (hex, 32).

    It covers the file's content, every setting its windows depend on and the pipeline's
    ``code_version``.
    """
    blob = {
        "schema": ITEM_SCHEMA,
        "code": code_version(),
        "file": file_sha256,
        "format": spec.format,
        "source_id": spec.source_id,
        "options": spec.options.model_dump(mode="json"),
        "retarget": retarget_config_dict(retarget) if get_format(spec.format).kind == "human" else None,
        "processing": processing.model_dump(mode="json"),
        "keywords": sorted(exclusion_keywords(filters)),
    }
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:32]


def run_item(
    spec: ItemSpec,
    pool: RetargeterPool,
    retarget: RetargetConfig,
    processing: ProcessingOptions,
    filters: FilterOptions,
    cache_dir: Path,
) -> tuple[dict[str, Any], Path]:
    """Process one dataset item, or find it in the cache (module doc).

    Returns:
        ``(meta, pack path)``: the item's meta (clips, metrics, rejections, failures) and its
        window pack in ``cache_dir``.

    Raises:
        Exception: Only unexpected errors (bugs, resources); bad input becomes a failure in
            ``meta`` and is cached like any result.
    """
    file_sha = sha256(spec.path) if spec.path.is_file() else "missing"
    key = item_key(spec, file_sha, retarget, processing, filters)
    path = Path(cache_dir) / f"{key}.npz"
    if path.is_file():
        try:
            return read_pack_meta(path), path
        except InvalidInput:
            logger.warning("item cache %s is unreadable; recomputing", path)
    meta: dict[str, Any] = {
        "schema": ITEM_SCHEMA,
        "key": key,
        "file_sha256": file_sha,
        "source_id": spec.source_id,
        "format": spec.format,
        "path": str(spec.path),
        "weight": spec.weight,
        "failure": None,
        "clips": [],
    }
    windows: list[Window] = []
    try:
        results = convert_file(spec, lambda: pool.get(retarget), filters, processing.min_frames)
    except InvalidInput as exc:
        meta["failure"] = ItemFailure(source_id=spec.source_id, field=exc.field, reason=str(exc)).model_dump()
        results = []
    for r in results:
        clip_id = f"{spec.source_id}/{r.name}"
        rejections = [x.model_dump() for x in r.rejections]
        error = r.error.model_dump() if r.error else None
        ws: list[Window] = []
        if r.trajectory is not None:
            try:
                ws = process_trajectory(r.trajectory, clip_id, processing, source=r.source)
            except InvalidInput as exc:  # too short once resampled, or non-finite features
                if exc.field == "too_short":
                    rejections.append(
                        RejectReason(filter="too_short", value=exc.reason, message=str(exc)).model_dump()
                    )
                else:
                    error = ItemFailure(
                        source_id=spec.source_id, clip=r.name, field=exc.field, reason=str(exc)
                    ).model_dump()
        windows += ws
        meta["clips"].append(
            {
                "name": r.name,
                "clip_id": clip_id,
                "metrics": r.metrics,
                "windows": len(ws),
                "frames": int(sum(w.length for w in ws)),
                "rejections": rejections,
                "error": error,
            }
        )
    n = len(windows)
    write_pack(path, windows, [spec.source_id] * n, [spec.weight] * n, meta=meta)
    return meta, path


def summarise(meta: Mapping[str, Any], filters: FilterOptions) -> dict[str, Any]:
    """Counts, failures and rejections of an item with the metric filters applied.

    Returns:
        ``{"key", "source_id", "counts": {sources, clips, windows, frames, rejected, failed},
        "accepted": [clip ids], "failures": [ItemFailure], "rejected": [ClipRejection]}`` (JSON).
    """
    counts = {"sources": 1, "clips": 0, "windows": 0, "frames": 0, "rejected": 0, "failed": 0}
    failures, rejected, accepted = [], [], []
    if meta.get("failure"):
        failures.append(meta["failure"])
        counts["failed"] += 1
    for clip in meta.get("clips", []):
        if clip.get("error"):
            failures.append(clip["error"])
            counts["failed"] += 1
            continue
        reasons = [RejectReason.model_validate(r) for r in clip.get("rejections", [])]
        if clip.get("metrics") is not None:
            reasons += metric_rejections(clip["metrics"], filters)
        if reasons:
            rejected.append(ClipRejection(clip_id=clip["clip_id"], reasons=reasons).model_dump())
            counts["rejected"] += 1
            continue
        accepted.append(clip["clip_id"])
        counts["clips"] += 1
        counts["windows"] += int(clip["windows"])
        counts["frames"] += int(clip["frames"])
    return {
        "key": meta.get("key"),
        "source_id": meta.get("source_id"),
        "counts": counts,
        "accepted": accepted,
        "failures": failures,
        "rejected": rejected,
    }
