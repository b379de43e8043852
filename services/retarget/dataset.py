"""The robot-space dataset: finalisation (shards, manifest, split, stats) and its reader.

Layout of ``<home>/datasets/<id>/`` (written at once, via ``ArtifactStore.staging``)::

    manifest.json            schema dreamctl.robot_space_dataset/1: counts (total, per source,
                             per split), per-clip metrics, rejected clips and failures with
                             reasons, shards with their SHA-256, the configuration used
    split.json               {"train": [window ids], "val": [...], "test": [...],
                              "sources": {source id: split}}
    stats.npz                mean (263,), std (263,) of the train windows (protos.motion
                             .feature_statistics; all windows if train is empty), windows, frames
    shards/shard_00000.npz   window packs (services.retarget.shards), ≤ shard_windows each

The split is by *source file*: ``split_of`` hashes the source id (``<format>:<path relative to
its data root>``), so every window of a recording — overlapping windows, keyword segments —
lands in the same split, and the assignment never depends on which other files are in the build.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from protos.api_retarget import DatasetOptions, SplitOptions
from protos.errors import InvalidInput
from protos.motion import FEATURE_DIM, FEATURE_FPS, feature_statistics
from protos.robot_dataset import DATASET_SCHEMA, SPLITS, RobotSpaceDataset, RobotSpaceSample
from services.common.artifacts import ArtifactKind, ArtifactStore, atomic_write_json, sha256
from services.retarget.items import summarise
from services.retarget.processing import Window
from services.retarget.shards import read_pack, window_from_pack, write_pack

__all__ = [
    "DATASET_SCHEMA",
    "SPLITS",
    "RobotSpaceDataset",
    "RobotSpaceSample",
    "finalise_dataset",
    "split_of",
]


def _require_clips(summaries: Sequence[Mapping[str, Any]]) -> None:
    """Refuse to commit a dataset without a single accepted clip (it could train nothing)."""
    totals = _zero_counts()
    for summary in summaries:
        _add(totals, summary["counts"])
    if totals["clips"]:
        return
    failures = [f for s in summaries for f in s["failures"]]
    first = f"; first: {failures[0]['source_id']}: {failures[0]['reason']}" if failures else ""
    raise InvalidInput(
        "sources",
        f"no clip was accepted: {totals['failed']} file(s) or clip(s) failed and {totals['rejected']} "
        f"clip(s) were rejected by the filters, of {len(summaries)} item(s){first}",
    )


def split_of(source_id: str, options: SplitOptions) -> str:
    """Split of a source file: SHA-256 of ``salt``, NUL, ``source_id`` read as a fraction in [0, 1)."""
    digest = hashlib.sha256(f"{options.salt}\0{source_id}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2**64
    if u < options.train:
        return "train"
    return "val" if u < options.train + options.val else "test"


def _zero_counts() -> dict[str, int]:
    return {"sources": 0, "clips": 0, "windows": 0, "frames": 0, "rejected": 0, "failed": 0}


def _add(into: dict[str, int], counts: Mapping[str, int]) -> None:
    for key, value in counts.items():
        into[key] = into.get(key, 0) + int(value)


def finalise_dataset(
    store: ArtifactStore,
    record: Mapping[str, Any],
    items: Sequence[tuple[Mapping[str, Any], Path | None]],
) -> Path:
    """Write the dataset of a build from its item results (module doc); idempotent.

    Args:
        store: The artifact store (the dataset goes to ``datasets/<record["id"]>``).
        record: The build record: ``id``, ``name``, ``created_at``, ``request`` (with
            ``options``), ``items`` (``index``, ``source``, ``source_id``, ``path``).
        items: Per record item, in order: ``(meta, window pack or None)`` as
            ``items.run_item`` gives them (a failed item has a meta with ``failure``).

    Returns:
        The dataset directory. If it was committed before, it is kept as it is.

    Raises:
        InvalidInput: No clip was accepted (every item failed, or the filters rejected every
            clip): nothing is committed and the build ends ``failed``, with the reasons.
    """
    dataset_id = str(record["id"])
    final = store.path(ArtifactKind.DATASETS, dataset_id)
    if final.exists():
        return final
    options = DatasetOptions.model_validate(record["request"].get("options", {}))
    _require_clips([summarise(meta, options.filters) for meta, _ in items])
    totals, per_source = _zero_counts(), [_zero_counts() for _ in record["request"]["sources"]]
    split_counts = {s: {"sources": 0, "windows": 0, "frames": 0} for s in SPLITS}
    clips: list[dict[str, Any]] = []
    rejected: list[dict[str, Any]] = []
    failures: list[dict[str, Any]] = []
    shards: list[dict[str, Any]] = []
    split_ids: dict[str, list[str]] = {s: [] for s in SPLITS}
    split_sources: dict[str, str] = {}
    train_features: list[np.ndarray] = []
    other_features: list[np.ndarray] = []
    buffer: list[tuple[Window, str, float, str]] = []
    with store.staging(ArtifactKind.DATASETS, dataset_id) as tmp:

        def flush() -> None:
            name = f"shards/shard_{len(shards):05d}.npz"
            ws, src, wts, spl = zip(*buffer, strict=True)
            write_pack(tmp / name, list(ws), list(src), list(wts), list(spl), meta={"dataset": dataset_id})
            shards.append({"path": name, "windows": len(ws), "frames": int(sum(w.length for w in ws))})
            buffer.clear()

        for item, (meta, pack_path) in zip(record["items"], items, strict=True):
            summary = summarise(meta, options.filters)
            source_id = str(item["source_id"])
            split = split_of(source_id, options.split)
            split_sources[source_id] = split
            _add(totals, summary["counts"])
            _add(per_source[int(item["source"])], summary["counts"])
            rejected += summary["rejected"]
            failures += summary["failures"]
            accepted = set(summary["accepted"])
            for clip in meta.get("clips", []):
                if clip["clip_id"] in accepted:
                    clips.append({**clip, "split": split, "source_id": source_id})
            if summary["counts"]["windows"]:
                split_counts[split]["sources"] += 1
            pack = read_pack(pack_path) if pack_path is not None and accepted else None
            for i in range(len(pack) if pack is not None else 0):
                window = window_from_pack(pack, i)  # type: ignore[arg-type]
                if window.clip_id not in accepted:
                    continue
                buffer.append((window, source_id, float(item["weight"]), split))
                split_ids[split].append(window.window_id)
                split_counts[split]["windows"] += 1
                split_counts[split]["frames"] += window.length
                (train_features if split == "train" else other_features).append(window.features)
                if len(buffer) >= options.shard_windows:
                    flush()
        if buffer:
            flush()
        for shard in shards:
            shard["sha256"] = sha256(tmp / str(shard["path"]))
        stats_from = train_features or other_features
        if stats_from:
            mean, std = feature_statistics(stats_from)
        else:
            mean, std = np.zeros(FEATURE_DIM, np.float32), np.ones(FEATURE_DIM, np.float32)
        np.savez(
            tmp / "stats.npz",
            mean=mean,
            std=std,
            windows=np.int64(len(stats_from)),
            frames=np.int64(sum(len(f) for f in stats_from)),
            split=np.array("train" if train_features else "all"),
        )
        atomic_write_json(tmp / "split.json", {**split_ids, "sources": split_sources})
        sources = [{**src, **per_source[k]} for k, src in enumerate(record["request"]["sources"])]
        manifest = {
            "schema": DATASET_SCHEMA,
            "id": dataset_id,
            "name": record.get("name"),
            "created_at": record.get("created_at"),
            "finalised_at": datetime.now(UTC).isoformat(),
            "fps": FEATURE_FPS,
            "feature_dim": FEATURE_DIM,
            "counts": totals,
            "per_source": sources,
            "splits": split_counts,
            "clips": clips,
            "rejected": rejected,
            "failures": failures,
            "shards": shards,
            "stats": {"path": "stats.npz", "computed_on": "train" if train_features else "all"},
            "config": {**options.model_dump(mode="json"), "retarget": record.get("retarget_config")},
            "items": [{k: item[k] for k in ("index", "source_id", "path")} for item in record["items"]],
        }
        atomic_write_json(tmp / "manifest.json", manifest)
    return final
