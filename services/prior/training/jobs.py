"""Prior trainings: submit to the ``prior-train`` stream, report progress, commit the checkpoint.

Job ``<id>`` (default: the model id) trains in ``<home>/runs/prior-train-<id>/``::

    checkpoint/      the resumable checkpoint (weights, EMA, optimiser state, TensorBoard ``tb/``),
                     saved every ``checkpoint_every`` steps and every ``train_save_every_s``
    progress.jsonl   one line per report: {"step", "loss", "time", "elapsed_s", "attempt"}

and, once done, commits ``<home>/checkpoints/<model>/`` (``config.json``, weights, EMA, statistics
and ``training.json``, the record of the job) through the store's staging rename. A checkpoint
there is therefore always a finished one, which the prior server then serves by id
(``services.prior.api.model_registry``). Same id ⇒ same paths: a re-claimed job resumes from ``checkpoint/``,
drops the progress lines past it and continues the step count.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from protos.api_prior import MAX_LOSS_POINTS, PriorTrainRequest, PriorTrainStatus
from protos.errors import InvalidInput
from protos.jobs import ACTIVE_STATUSES, JobStatus
from services.common.artifacts import ArtifactKind, atomic_write_json
from services.common.progress import ProgressLog, subsample
from services.common.queue import JobService
from services.prior.config import TRAIN_QUEUE_KIND, PriorSettings

__all__ = ["COMMITTED_FILES", "ProgressLog", "TrainingConflict", "TrainingsService", "subsample"]

COMMITTED_FILES = ("config.json", "model.safetensors", "ema.safetensors", "stats.safetensors")
"""What of the run's checkpoint goes into the committed model (not the optimiser state)."""

_ACTIVE_SCAN = 1000
"""Newest jobs scanned for an active training of the same model at submit."""


class TrainingConflict(InvalidInput):
    """The request clashes with an existing job or checkpoint (HTTP 409, naming the field)."""


class TrainingsService(JobService):
    """Training bookkeeping shared by the API and the train workers."""

    KIND = TRAIN_QUEUE_KIND

    settings: PriorSettings
    """Service settings."""

    def run_dir(self, job_id: str) -> Path:
        """The job's run directory, ``<home>/runs/prior-train-<id>``."""
        return self.store.kind_dir(ArtifactKind.RUNS) / f"prior-train-{job_id}"

    def model_dir(self, model: str) -> Path:
        """The committed checkpoint of ``model``."""
        return self.store.path(ArtifactKind.CHECKPOINTS, model)

    def dataset_dir(self, dataset: str) -> Path:
        """A robot-space dataset of the store."""
        return self.store.path(ArtifactKind.DATASETS, dataset)

    def progress(self, job_id: str) -> ProgressLog:
        """The job's progress log."""
        return ProgressLog(self.run_dir(job_id) / "progress.jsonl", ("step", "loss"))

    def submit(self, request: PriorTrainRequest) -> tuple[str, bool]:
        """Queue a training; ``(job id, created)``, ``created`` False when the same job exists.

        Raises:
            InvalidInput: no such dataset (``body.dataset``).
            TrainingConflict: the job id exists with another request (``body.job_id``, or
                ``body.model`` when the id is the default), the model's checkpoint exists, or an
                active job trains the same model (``body.model``).
        """
        from services.prior.training.loop import TRAIN_PRESETS

        if not (self.dataset_dir(request.dataset) / "manifest.json").is_file():
            raise InvalidInput(
                "body.dataset",
                f"no dataset {request.dataset!r} in {self.store.kind_dir(ArtifactKind.DATASETS)} "
                "(build one with POST /v1/datasets on the retarget service)",
            )
        preset = TRAIN_PRESETS[request.preset]
        payload = {
            "dataset": request.dataset,
            "model": request.model,
            "preset": request.preset,
            "steps": request.steps or preset.steps,
            "batch_size": request.batch_size or preset.batch_size,
            "checkpoint_every": request.checkpoint_every or preset.checkpoint_every,
            "seed": request.seed,
        }
        job_id = request.job_id or request.model
        existing = self.queue.get(job_id)
        if existing is not None:
            if existing.payload != payload:
                field = "body.job_id" if request.job_id else "body.model"
                raise TrainingConflict(
                    field, f"training job {job_id!r} exists with another request: {existing.payload}"
                )
            return job_id, False
        if self.store.exists(ArtifactKind.CHECKPOINTS, request.model):
            raise TrainingConflict("body.model", f"checkpoint {request.model!r} exists; choose another id")
        for job in self.queue.list_jobs(limit=_ACTIVE_SCAN):
            if job.status in ACTIVE_STATUSES and job.payload.get("model") == request.model:
                raise TrainingConflict("body.model", f"job {job.id!r} is training {request.model!r} already")
        self.queue.submit(payload, job_id=job_id)
        return job_id, True

    def status(self, job_id: str) -> PriorTrainStatus:
        """The job's status and training curve.

        Raises:
            KeyError: no such job.
        """
        state = self.queue.get(job_id)
        if state is None:
            raise KeyError(job_id)
        p = state.payload
        lines = self.progress(job_id).read()
        last = lines[-1] if lines else {}
        result = state.result or {}
        done = state.status == JobStatus.SUCCEEDED
        return PriorTrainStatus(
            id=job_id,
            status=state.status,
            model=str(p["model"]),
            dataset=str(p["dataset"]),
            preset=str(p["preset"]),
            step=int(last.get("step", 0)),
            steps=int(p["steps"]),
            batch_size=int(p["batch_size"]),
            loss=last.get("loss"),
            losses=subsample([(int(e["step"]), float(e["loss"])) for e in lines], MAX_LOSS_POINTS),
            metrics=dict(result.get("metrics", {})) if done else {},
            progress=state.progress,
            attempts=state.attempts,
            message=state.message,
            error=state.error,
            elapsed_s=float(last.get("elapsed_s", 0.0)),
            created_at=state.created_at,
            finished_at=state.finished_at,
        )

    def cancel(self, job_id: str) -> bool:
        """Cancel a queued or running job (the worker saves and stops within a poll interval).

        Raises:
            KeyError: no such job.
        """
        if self.queue.get(job_id) is None:
            raise KeyError(job_id)
        return self.queue.cancel(job_id)

    def commit(self, job_id: str, model: str, checkpoint: Path, record: dict[str, Any]) -> Path:
        """Commit the run's finished checkpoint as ``<home>/checkpoints/<model>`` (idempotent).

        Raises:
            TrainingConflict: another writer committed ``model`` first (the job fails, naming it).
        """
        with self.store.staging(ArtifactKind.CHECKPOINTS, model) as tmp:
            for name in COMMITTED_FILES:
                if (checkpoint / name).is_file():
                    shutil.copyfile(checkpoint / name, tmp / name)
            atomic_write_json(tmp / "training.json", {"job_id": job_id, **record})
        return self.committed(job_id, model)

    def committed(self, job_id: str, model: str) -> Path:
        """``<home>/checkpoints/<model>`` when this job committed it (else ``TrainingConflict``)."""
        final = self.model_dir(model)
        try:
            owner = json.loads((final / "training.json").read_text()).get("job_id")
        except (OSError, ValueError):
            owner = None
        if owner != job_id:
            raise TrainingConflict("model", f"checkpoint {model!r} was written by someone else meanwhile")
        return final
