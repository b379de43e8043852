"""Job handlers of the ``retarget`` stream and the worker process that runs them.

Two job types (``payload["type"]``), both idempotent:

``item``
    One source file of a dataset build: ``items.run_item`` (read → keyword filter → retarget
    with the process's shared ``Retargeter`` → windows → item cache), then the item pointer
    ``<work dir>/items/<index>.json`` is written atomically and ``DatasetsService.item_done``
    counts it; the report that completes the build submits the finalisation. Bad input is a
    recorded failure, not an exception; any other error is retried, and on the last attempt it
    too becomes the item's failure, so a build always finishes.
``finalise``
    ``dataset.finalise_dataset`` from the record and every item pointer (an item without one
    is listed as failed with its job's error). A rerun after a crash re-does the cheap part only.

A worker process (``dreamctl retarget worker --concurrency N``) runs N queue workers on threads
that share one ``RetargeterPool``, so each solver compiles once per process (and, through the
persistent compilation cache, once per machine).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from protos.api_retarget import FilterOptions, ItemFailure, ProcessingOptions
from protos.errors import InvalidInput
from protos.jobs import JobState
from services.common.artifacts import atomic_write_json
from services.common.queue import JobContext
from services.common.settings import resolve_data_path
from services.retarget.builds import DatasetsService, cache_dir, work_dir
from services.retarget.dataset import finalise_dataset
from services.retarget.formats import FormatOptions
from services.retarget.items import (
    ITEM_SCHEMA,
    ItemSpec,
    RetargeterPool,
    parse_retarget_config,
    run_item,
    summarise,
)
from services.retarget.jit_cache import enable_compilation_cache
from services.retarget.service_config import RetargetServiceSettings

__all__ = ["RetargetHandler", "run_worker"]

logger = logging.getLogger(__name__)


class RetargetHandler:
    """The ``retarget`` job handler: ``handler(job, ctx) -> result`` for ``services.common.queue.Worker``.

    Args:
        service: Builds bookkeeping (Redis, store, settings).
        pool: The process's shared retargeters.
    """

    def __init__(self, service: DatasetsService, pool: RetargeterPool | None = None) -> None:
        self.service = service
        """Builds bookkeeping."""
        self.pool = pool or RetargeterPool()
        """Shared retargeters."""

    def __call__(self, job: JobState, ctx: JobContext) -> dict[str, Any]:
        """Run a job: dispatch on ``payload["type"]``."""
        kind = job.payload.get("type")
        if kind == "item":
            return self.item(job, ctx)
        if kind == "finalise":
            return self.finalise(job, ctx)
        raise InvalidInput("type", f"unknown retarget job type {kind!r}")

    def _pointer(self, dataset_id: str, index: int) -> Path:
        return work_dir(self.service.store, dataset_id) / "items" / f"{index:05d}.json"

    def item(self, job: JobState, ctx: JobContext) -> dict[str, Any]:
        """Run one dataset item (module doc)."""
        p = job.payload
        dataset_id, index = str(p["dataset"]), int(p["index"])
        filters = FilterOptions.model_validate(p["filters"])
        pack: Path | None = None
        try:
            spec = ItemSpec(
                source_id=p["source_id"],
                format=p["format"],
                path=resolve_data_path(self.service.settings, p["path"], "path"),
                options=FormatOptions.parse(p["options"]),
                weight=float(p["weight"]),
            )
            ctx.progress(0.05, f"processing {spec.path.name}")
            meta, pack = run_item(
                spec,
                self.pool,
                parse_retarget_config(p["retarget"]),
                ProcessingOptions.model_validate(p["processing"]),
                filters,
                cache_dir(self.service.store),
            )
        except Exception as exc:  # bad input always; anything else once retries are used up
            if not isinstance(exc, InvalidInput) and ctx.attempt < job.max_attempts:
                raise
            logger.warning("dataset %s item %d failed: %s", dataset_id, index, exc)
            failure = ItemFailure(
                source_id=p["source_id"],
                field=getattr(exc, "field", None),
                reason=f"{type(exc).__name__}: {exc}",
            )
            meta = {
                "schema": ITEM_SCHEMA,
                "source_id": p["source_id"],
                "failure": failure.model_dump(),
                "clips": [],
            }
        summary = summarise(meta, filters)
        atomic_write_json(
            self._pointer(dataset_id, index),
            {"index": index, "pack": pack.name if pack else None, "meta": meta},  # a name in the cache dir
        )
        done = self.service.item_done(dataset_id, index, summary)
        if done >= int(p["total"]):
            self.service.submit_finalise(dataset_id)
        return {"dataset": dataset_id, "index": index, "key": meta.get("key"), "counts": summary["counts"]}

    def finalise(self, job: JobState, ctx: JobContext) -> dict[str, Any]:
        """Write the dataset (module doc)."""
        dataset_id = str(job.payload["dataset"])
        record = self.service.record(dataset_id)
        items: list[tuple[dict[str, Any], Path | None]] = []
        for n, item in enumerate(record["items"]):
            pointer = self._pointer(dataset_id, int(item["index"]))
            if pointer.is_file():
                data = json.loads(pointer.read_text())
                pack = cache_dir(self.service.store) / data["pack"] if data.get("pack") else None
                meta = data["meta"]
            else:
                state = self.service.queue.get(self.service.item_job_id(dataset_id, int(item["index"])))
                why = f"item never finished ({state.status}: {state.error})" if state else "item job missing"
                meta = {
                    "source_id": item["source_id"],
                    "clips": [],
                    "failure": ItemFailure(source_id=item["source_id"], reason=why).model_dump(),
                }
                pack = None
            items.append((meta, pack))
            ctx.progress(0.5 * (n + 1) / len(record["items"]), "collecting items")
        path = finalise_dataset(self.service.store, record, items)
        manifest = json.loads((path / "manifest.json").read_text())
        logger.info("dataset %s finalised at %s: %s", dataset_id, path, manifest["counts"])
        return {"dataset": dataset_id, "path": str(path), "counts": manifest["counts"]}


def run_worker(settings: RetargetServiceSettings, concurrency: int | None = None) -> int:
    """Serve the ``retarget`` stream until SIGTERM/SIGINT; returns the number of jobs run.

    Args:
        settings: Service settings (Redis, home, queue tuning, compilation cache).
        concurrency: Worker threads sharing one retargeter pool; default ``settings.concurrency``.
    """
    enable_compilation_cache(settings.compilation_cache)
    return DatasetsService.serve(settings, RetargetHandler, threads=concurrency or settings.concurrency)
