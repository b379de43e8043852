"""Dataset builds over the ``retarget`` job stream: plan, submit, track, finalise.

A build is planned from a ``CreateDatasetRequest`` (``plan_build``): every source path is
confined to the data roots and expanded to files; the plan is the *record*, written to
``<home>/datasets/.work/<id>/dataset.json``. Then one job per file is submitted with the id
``<dataset id>.<index>`` (deterministic, so submitting twice is a no-op). Workers run each
item (``services.retarget.worker``) and report it with ``item_done``, which adds the index to a
Redis set and the item's counts to a hash in one script — only the first report of an index
counts, so a retried item is never counted twice. The report that completes the set submits the
finalisation job ``<dataset id>.finalise``; ``status`` submits it too when every item job is
final although some never reported (their worker died on the last attempt), so a build always
finishes. Keys: ``{prefix}:retarget:dataset:{id}:done`` (set), ``…:counts`` (hash),
``…:items`` (hash index → summary JSON), ``…:request`` (request hash, claims the id).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import redis

from protos.api_retarget import (
    ClipRejection,
    CreateDatasetRequest,
    CreateDatasetResponse,
    DatasetCounts,
    DatasetList,
    DatasetStatus,
    ItemFailure,
    Progress,
)
from protos.errors import InvalidInput
from protos.jobs import ACTIVE_STATUSES, JobStatus
from services.common.artifacts import ArtifactKind, ArtifactStore, atomic_write_json
from services.common.queue import JobService
from services.common.settings import CommonSettings, public_path, resolve_data_path, resolve_data_paths
from services.retarget.formats import FormatOptions, expand_paths, get_format
from services.retarget.items import (
    ItemSpec,
    RetargeterPool,
    parse_retarget_config,
    retarget_config_dict,
    run_item,
)
from services.retarget.service_config import QUEUE_KIND, RetargetServiceSettings

__all__ = [
    "DatasetExists",
    "DatasetsService",
    "build_local",
    "cache_dir",
    "plan_build",
    "source_id",
    "work_dir",
]

logger = logging.getLogger(__name__)

RECORD_SCHEMA = "dreamctl.dataset_build/1"
"""Schema of ``dataset.json``."""

_DONE = """
if redis.call('SADD', KEYS[1], ARGV[1]) == 1 then
  redis.call('HSET', KEYS[3], ARGV[1], ARGV[2])
  for i = 3, #ARGV, 2 do redis.call('HINCRBY', KEYS[2], ARGV[i], ARGV[i + 1]) end
end
return redis.call('SCARD', KEYS[1])
"""


def _text(value: bytes | str) -> str:
    return value.decode() if isinstance(value, bytes) else value


class DatasetExists(Exception):
    """A dataset of that name exists and was built from a different request."""


def work_dir(store: ArtifactStore, dataset_id: str) -> Path:
    """Build state of a dataset: ``<home>/datasets/.work/<id>`` (record, item pointers)."""
    return store.kind_dir(ArtifactKind.DATASETS) / ".work" / dataset_id


def cache_dir(store: ArtifactStore) -> Path:
    """Item results shared by every build, keyed by file hash and settings: ``<home>/datasets/.cache``."""
    return store.kind_dir(ArtifactKind.DATASETS) / ".cache"


def source_id(fmt: str, path: Path, roots: list[Path]) -> str:
    """``<format>:<path relative to the first data root holding it>`` (POSIX), stable across machines."""
    for root in roots:
        if path.is_relative_to(root):
            return f"{fmt}:{path.relative_to(root).as_posix()}"
    return f"{fmt}:{path.as_posix()}"


def _request_hash(request: CreateDatasetRequest) -> str:
    return hashlib.sha256(request.model_dump_json().encode()).hexdigest()


def plan_build(request: CreateDatasetRequest, settings: CommonSettings) -> dict[str, Any]:
    """Validate a request against the data roots and expand its sources into items (the record).

    Raises:
        InvalidInput: Naming the field as ``body.sources.<i>.<field>`` or ``body.options.<field>``:
            unknown format, bad format options, a path outside the data roots, a path that
            matches no file, a file named by two sources, bad retargeting overrides.
    """
    retarget = parse_retarget_config(request.options.retarget, "body.options.retarget")
    items: list[dict[str, Any]] = []
    seen: dict[Path, int] = {}
    for i, src in enumerate(request.sources):
        where = f"body.sources.{i}"
        try:
            get_format(src.format)
        except InvalidInput as exc:
            raise InvalidInput(f"{where}.format", exc.reason) from None
        try:
            options = FormatOptions.parse(src.options)
        except InvalidInput as exc:
            raise InvalidInput(f"{where}.options.{exc.field}", exc.reason) from None
        files: list[Path] = []
        for match in resolve_data_paths(settings, src.path, f"{where}.path"):
            if match.is_dir():
                try:
                    found = expand_paths(src.format, match)
                except InvalidInput as exc:
                    raise InvalidInput(f"{where}.path", exc.reason) from None
                files += [resolve_data_path(settings, str(f), f"{where}.path") for f in found]
            elif match.is_file():
                files.append(match)
        if not files:
            raise InvalidInput(f"{where}.path", f"{src.path!r} matches no files")
        for f in sorted(set(files)):
            if f in seen:
                raise InvalidInput(f"{where}.path", f"{f} is also named by sources.{seen[f]}")
            seen[f] = i
            items.append(
                {
                    "index": len(items),
                    "source": i,
                    "format": src.format,
                    "path": str(f),
                    "source_id": source_id(src.format, f, settings.data_roots),
                    "options": options.model_dump(mode="json"),
                    "weight": src.weight,
                }
            )
    digest = _request_hash(request)
    return {
        "schema": RECORD_SCHEMA,
        "id": request.name or f"ds-{digest[:12]}",
        "name": request.name,
        "request_sha256": digest,
        "created_at": datetime.now(UTC).isoformat(),
        "request": request.model_dump(mode="json"),
        "retarget_config": retarget_config_dict(retarget),
        "items": items,
    }


class DatasetsService(JobService):
    """Submits and tracks dataset builds (the domain side of ``/v1/datasets``).

    Args:
        settings: Service settings (data roots, queue prefix, attempts, claim timeout).
        client: Redis client.
        store: Artifact store.
    """

    KIND = QUEUE_KIND

    def __init__(self, settings: RetargetServiceSettings, client: redis.Redis, store: ArtifactStore) -> None:
        super().__init__(settings, client, store)
        self.redis = client
        """Redis client."""
        self._done = client.register_script(_DONE)

    def _key(self, dataset_id: str, what: str) -> str:
        return f"{self.settings.queue_prefix}:retarget:dataset:{dataset_id}:{what}"

    @staticmethod
    def item_job_id(dataset_id: str, index: int) -> str:
        """Job id of item ``index``."""
        return f"{dataset_id}.{index:05d}"

    @staticmethod
    def finalise_job_id(dataset_id: str) -> str:
        """Job id of the finalisation."""
        return f"{dataset_id}.finalise"

    def record(self, dataset_id: str) -> dict[str, Any]:
        """The build record of a dataset.

        Raises:
            KeyError: No such dataset.
        """
        path = work_dir(self.store, dataset_id) / "dataset.json"
        if not path.is_file():
            raise KeyError(dataset_id)
        return json.loads(path.read_text())  # type: ignore[no-any-return]

    def create(self, request: CreateDatasetRequest) -> CreateDatasetResponse:
        """Plan a build, write its record and submit one job per file (idempotent).

        Raises:
            InvalidInput: The request is invalid (see ``plan_build``).
            DatasetExists: The name is taken by a different request.
        """
        record = plan_build(request, self.settings)
        dataset_id = record["id"]
        path = work_dir(self.store, dataset_id) / "dataset.json"
        claimed = bool(self.redis.set(self._key(dataset_id, "request"), record["request_sha256"], nx=True))
        stored = self.redis.get(self._key(dataset_id, "request"))
        if path.is_file():
            existing = self.record(dataset_id)
            claimed = False
            if existing["request_sha256"] != record["request_sha256"]:
                raise DatasetExists(f"dataset {dataset_id!r} exists and was built from another request")
            record = existing
        elif stored is None or _text(stored) != record["request_sha256"]:
            raise DatasetExists(f"dataset {dataset_id!r} is being created from another request")
        else:
            atomic_write_json(path, record)
        common = {k: request.options.model_dump(mode="json")[k] for k in ("processing", "filters")}
        for item in record["items"]:
            payload = {"type": "item", "dataset": dataset_id, "total": len(record["items"]), **item, **common}
            payload["retarget"] = record["retarget_config"]
            self.queue.submit(payload, job_id=self.item_job_id(dataset_id, item["index"]))
        logger.info("dataset %s: %d item(s) submitted", dataset_id, len(record["items"]))
        return CreateDatasetResponse(id=dataset_id, items=len(record["items"]), created=bool(claimed))

    def item_done(self, dataset_id: str, index: int, summary: Mapping[str, Any]) -> int:
        """Record a finished item (counted once per index); returns how many items are done."""
        counts = [x for k, v in summary["counts"].items() for x in (k, int(v))]
        keys = [self._key(dataset_id, w) for w in ("done", "counts", "items")]
        return int(self._done(keys=keys, args=[index, json.dumps(summary), *counts]))

    def submit_finalise(self, dataset_id: str) -> bool:
        """Submit the finalisation job (a no-op if it was submitted before)."""
        job_id = self.finalise_job_id(dataset_id)
        if self.queue.get(job_id) is not None:
            return False
        self.queue.submit({"type": "finalise", "dataset": dataset_id}, job_id=job_id)
        logger.info("dataset %s: all items done, finalisation submitted", dataset_id)
        return True

    def status(self, dataset_id: str, details: bool = True) -> DatasetStatus:
        """Status, progress, counts, failures and rejections of a build.

        Raises:
            KeyError: No such dataset.
        """
        record = self.record(dataset_id)
        final = self.store.path(ArtifactKind.DATASETS, dataset_id)
        total = len(record["items"])
        base = {"id": dataset_id, "name": record.get("name"), "created_at": record["created_at"]}
        manifest_path = final / "manifest.json"
        if manifest_path.is_file():
            manifest = json.loads(manifest_path.read_text())
            return DatasetStatus(
                **base,
                status="succeeded",
                progress=Progress(done=total, total=total),
                counts=DatasetCounts(**manifest["counts"]),
                failures=[ItemFailure(**f) for f in manifest["failures"]] if details else [],
                rejected=[ClipRejection(**r) for r in manifest["rejected"]] if details else [],
                path=public_path(self.settings, final),
            )
        done_ids = {int(x) for x in self.redis.smembers(self._key(dataset_id, "done"))}
        counts = {_text(k): int(v) for k, v in self.redis.hgetall(self._key(dataset_id, "counts")).items()}
        failures: list[ItemFailure] = []
        rejected: list[ClipRejection] = []
        if details:
            for raw in self.redis.hvals(self._key(dataset_id, "items")):
                summary = json.loads(raw)
                failures += [ItemFailure(**f) for f in summary["failures"]]
                rejected += [ClipRejection(**r) for r in summary["rejected"]]
        pending = [it for it in record["items"] if it["index"] not in done_ids]
        states = [self.queue.get(self.item_job_id(dataset_id, it["index"])) for it in pending]
        done_ids |= {int(x) for x in self.redis.smembers(self._key(dataset_id, "done"))}  # finished meanwhile
        active = [s for s in states if s is not None and s.status in ACTIVE_STATUSES]
        missing = sum(
            1 for it, s in zip(pending, states, strict=True) if s is None and it["index"] not in done_ids
        )
        lost = [
            (it, s)
            for it, s in zip(pending, states, strict=True)
            if it["index"] not in done_ids and s is not None and s.status not in ACTIVE_STATUSES
        ]
        for it, s in lost:
            failures.append(
                ItemFailure(source_id=it["source_id"], reason=f"job {s.status}: {s.error or 'no error'}")
            )
        counts["failed"] = counts.get("failed", 0) + len(lost)
        fin = self.queue.get(self.finalise_job_id(dataset_id))
        if fin is None and not active and not missing and total:
            self.submit_finalise(dataset_id)  # every item job is final, some never reported
            fin = self.queue.get(self.finalise_job_id(dataset_id))
        error = None
        if missing:
            error = f"{missing} item job(s) missing from Redis; POST the same request again to resubmit them"
        if fin is not None and fin.status in (JobStatus.FAILED, JobStatus.DEAD, JobStatus.CANCELLED):
            status, error = "failed", fin.error
        elif fin is not None:
            status = "finalising"
        else:
            running = any(s.status == JobStatus.RUNNING for s in active)
            status = "running" if done_ids or running else "queued"
        return DatasetStatus(
            **base,
            status=status,  # type: ignore[arg-type]
            progress=Progress(done=len(done_ids) + len(lost), total=total),
            counts=DatasetCounts(**counts),
            failures=failures,
            rejected=rejected,
            error=error,
        )

    def list(self) -> DatasetList:
        """Every dataset with a record, newest first (without failure details)."""
        root = self.store.kind_dir(ArtifactKind.DATASETS) / ".work"
        ids = sorted(p.parent.name for p in root.glob("*/dataset.json")) if root.is_dir() else []
        found = [self.status(i, details=False) for i in ids]
        return DatasetList(datasets=sorted(found, key=lambda s: s.created_at, reverse=True))


def build_local(
    request: CreateDatasetRequest,
    settings: CommonSettings,
    store: ArtifactStore,
    pool: RetargeterPool | None = None,
) -> Path:
    """Build a dataset in this process, without Redis (same items, cache and finalisation).

    Returns:
        The dataset directory.

    Raises:
        InvalidInput: The request is invalid (see ``plan_build``).
    """
    from tqdm import tqdm

    from services.retarget.dataset import finalise_dataset

    record = plan_build(request, settings)
    atomic_write_json(work_dir(store, record["id"]) / "dataset.json", record)
    pool = pool or RetargeterPool()
    retarget = parse_retarget_config(record["retarget_config"])
    opts = request.options
    results: list[tuple[dict[str, Any], Path | None]] = []
    for item in tqdm(record["items"], desc=f"dataset {record['id']}", unit="file"):
        spec = ItemSpec(
            item["source_id"],
            item["format"],
            Path(item["path"]),
            FormatOptions.parse(item["options"]),
            item["weight"],
        )
        results.append(run_item(spec, pool, retarget, opts.processing, opts.filters, cache_dir(store)))
    return finalise_dataset(store, record, results)
