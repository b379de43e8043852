"""Reference batches: submit to the ``prior-batch`` stream, report progress, commit and page artifacts.

A batch's id is its task and a hash of its request and model, so the same request is the same
batch (idempotent submit; a finished batch is an immutable artifact). While it runs, its rounds
live in ``<home>/batches/.work/<id>/rounds/`` (``services.prior.batches.rounds``); the job finishes by
committing ``<home>/batches/<id>/`` — ``manifest.json`` and the first ``count`` accepted
trajectories in round order as ``trajectories/NNNNNN.npz`` — through the store's staging rename.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from protos.api_prior import BATCH_MANIFEST_SCHEMA, BatchCreated, BatchStatus, CreateBatchRequest
from protos.errors import InvalidInput
from protos.jobs import JobState, JobStatus
from protos.trajectory import RobotTrajectory
from services.common.artifacts import ArtifactKind, ArtifactStore, atomic_write_json
from services.common.queue import JobService
from services.prior.api.model_registry import RegisteredModel
from services.prior.batches.rounds import read_rounds, round_files
from services.prior.config import QUEUE_KIND, PriorSettings
from services.prior.filters.registry import Filter
from services.prior.tasks import get_task

__all__ = ["BatchesService", "batch_id", "work_dir"]


def batch_id(request: CreateBatchRequest, model: str) -> str:
    """``<task>-<12 hex of sha256(request, model, the task template's config)>``.

    The template's config (its distributions, stance, filters, post-optimisation weights) is part
    of the key, so a batch drawn under an older template is never returned for a changed one.
    """
    from pydantic_core import to_jsonable_python

    from services.prior.tasks import TASKS

    template = to_jsonable_python(TASKS[request.task]) if request.task in TASKS else None
    key = {"request": request.model_dump(mode="json"), "model": model, "template": template}
    text = json.dumps(key, sort_keys=True)
    return f"{request.task}-{hashlib.sha256(text.encode()).hexdigest()[:12]}"


def work_dir(store: ArtifactStore, bid: str) -> Path:
    """Rounds of a running batch: ``<home>/batches/.work/<id>``."""
    return store.kind_dir(ArtifactKind.BATCHES) / ".work" / bid


def _measured(rounds: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per filter: min / median / max of what it measured over every judged clip."""
    values: dict[str, list[float]] = {}
    for r in rounds:
        for name, vs in r.get("values", {}).items():
            values.setdefault(name, []).extend(vs)
    return {
        name: {"n": len(vs), "min": min(vs), "median": float(np.median(vs)), "max": max(vs)}
        for name, vs in values.items()
        if vs
    }


def _totals(rounds: list[dict[str, Any]]) -> tuple[int, int, dict[str, int]]:
    sampled = sum(int(r["sampled"]) for r in rounds)
    accepted = sum(int(r["accepted"]) for r in rounds)
    rejections: dict[str, int] = {}
    for r in rounds:
        for name, n in r["rejections"].items():
            rejections[name] = rejections.get(name, 0) + int(n)
    return sampled, accepted, rejections


class BatchesService(JobService):
    """Batch bookkeeping shared by the API and the workers."""

    KIND = QUEUE_KIND

    settings: PriorSettings
    """Service settings."""

    def create(self, request: CreateBatchRequest, model: RegisteredModel) -> BatchCreated:
        """Submit a batch (a no-op returning ``created=False`` if the same batch exists)."""
        template = get_task(request.task)
        T = request.num_frames or template.num_frames
        if template.min_num_frames > T:
            raise InvalidInput(
                "body.num_frames", f"{request.task} needs at least {template.min_num_frames} frames, got {T}"
            )
        for i, spec in enumerate(request.filters or ()):
            try:
                Filter(spec.name, spec.params)
            except InvalidInput as exc:
                sub = exc.field.removeprefix("filters.").removeprefix(f"{spec.name}.")
                raise InvalidInput(f"body.filters.{i}.{sub}", exc.reason) from None
        bid = batch_id(request, model.id)
        existing = self.queue.get(bid)
        if existing is not None or self.store.exists(ArtifactKind.BATCHES, bid):
            status = existing.status.value if existing else JobStatus.SUCCEEDED.value
            return BatchCreated(id=bid, status=status, created=False)
        payload = {
            "request": request.model_dump(mode="json"),
            "model": model.id,
            "checkpoint": str(model.path),
        }
        self.queue.submit(payload, job_id=bid)
        return BatchCreated(id=bid, status=JobStatus.QUEUED.value, created=True)

    def manifest(self, bid: str) -> dict[str, Any] | None:
        """The committed manifest, or None while the batch is not committed."""
        path = self.store.path(ArtifactKind.BATCHES, bid) / "manifest.json"
        return json.loads(path.read_text()) if path.is_file() else None

    def status(self, bid: str) -> BatchStatus:
        """Progress of a batch, from its manifest when committed, else its job and stored rounds.

        Raises:
            KeyError: no such batch.
        """
        job = self.queue.get(bid)
        manifest = self.manifest(bid)
        if job is None and manifest is None:
            raise KeyError(bid)
        if manifest is not None:
            c = manifest["counts"]
            request = CreateBatchRequest.model_validate(manifest["request"])
            rounds, sampled, accepted, rejections = c["rounds"], c["sampled"], c["stored"], c["rejections"]
            model, status, measured = manifest["model"], JobStatus.SUCCEEDED, manifest.get("measured", {})
            accepted_all = c["accepted"]
        else:
            assert job is not None
            request = CreateBatchRequest.model_validate(job.payload["request"])
            done = read_rounds(work_dir(self.store, bid))
            sampled, accepted_all, rejections = _totals(done)
            rounds, accepted, model = len(done), min(accepted_all, request.count), job.payload["model"]
            measured = _measured(done)
            status = job.status if job.status != JobStatus.SUCCEEDED else JobStatus.RUNNING
        return BatchStatus(
            id=bid,
            task=request.task,
            status=status.value,
            model=model,
            request=request,
            count=request.count,
            accepted=accepted,
            sampled=sampled,
            budget=request.budget,
            rounds=rounds,
            acceptance_rate=accepted_all / sampled if sampled else None,
            rejections=rejections,
            measured=measured,
            complete=manifest is not None and accepted >= request.count,
            progress=1.0 if manifest is not None else min(1.0, accepted / request.count),
            error=job.error if job is not None else None,
            created_at=job.created_at if job is not None else None,
            finished_at=job.finished_at if job is not None else None,
        )

    def finalise(self, job: JobState) -> dict[str, Any]:
        """Commit the artifact from the stored rounds (idempotent); returns the manifest."""
        bid = job.id
        existing = self.manifest(bid)
        if existing is not None:
            return existing
        request = CreateBatchRequest.model_validate(job.payload["request"])
        work = work_dir(self.store, bid)
        rounds = read_rounds(work)
        sampled, accepted, rejections = _totals(rounds)
        files = [f for r in rounds for f in round_files(work, int(r["round"]), int(r["accepted"]))]
        files = files[: request.count]
        manifest = {
            "schema": BATCH_MANIFEST_SCHEMA,
            "id": bid,
            "request": request.model_dump(mode="json"),
            "model": job.payload["model"],
            "checkpoint": job.payload["checkpoint"],
            "num_frames": request.num_frames or get_task(request.task).num_frames,
            "counts": {
                "rounds": len(rounds),
                "sampled": sampled,
                "accepted": accepted,
                "stored": len(files),
                "rejections": rejections,
            },
            "measured": _measured(rounds),
            "complete": len(files) >= request.count,
            "trajectories": [f"trajectories/{i:06d}.npz" for i in range(len(files))],
        }
        with self.store.staging(ArtifactKind.BATCHES, bid) as tmp:
            (tmp / "trajectories").mkdir()
            for i, f in enumerate(files):
                shutil.copyfile(f, tmp / "trajectories" / f"{i:06d}.npz")
            atomic_write_json(tmp / "manifest.json", manifest)
        shutil.rmtree(work, ignore_errors=True)
        committed = self.manifest(bid)
        assert committed is not None
        return committed

    def page(self, bid: str, offset: int, limit: int) -> tuple[int, list[tuple[int, RobotTrajectory]]]:
        """``(total, [(index, trajectory)])`` of a committed batch.

        Raises:
            KeyError: no such batch.
            LookupError: the batch exists but is not finished yet.
        """
        manifest = self.manifest(bid)
        if manifest is None:
            if self.queue.get(bid) is None:
                raise KeyError(bid)
            raise LookupError(bid)
        root = self.store.path(ArtifactKind.BATCHES, bid)
        names = manifest["trajectories"]
        return len(names), [
            (i, RobotTrajectory.load(root / names[i])) for i in range(offset, min(len(names), offset + limit))
        ]
