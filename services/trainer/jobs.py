"""Training jobs: submission, status from the queue and the run's progress, the policy archive.

Job ``<id>`` trains in ``$DREAMCTL_HOME/runs/<id>/`` (checkpoints, TensorBoard, progress.jsonl)
and exports into ``$DREAMCTL_HOME/policies/<id>/`` — the artifact id the gateway loads
(``POST /v1/policies {"artifact_id": id}``). Same id ⇒ same paths, so a reclaimed job resumes.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path
from typing import Any

from protos.api_trainer import CurvePoint, TrainCurve, TrainJobRequest, TrainJobStatus
from protos.errors import InvalidInput
from protos.jobs import JobState, JobStatus
from services.common.artifacts import ArtifactKind
from services.common.progress import ProgressLog, subsample
from services.common.queue import JobService
from services.common.settings import resolve_data_path
from services.trainer.config import QUEUE_KIND, TrainerSettings, progress_log

__all__ = ["EVAL_FILE", "VIDEO_FILE", "TrainJobs"]

EVAL_FILE = "eval.json"
"""The post-training evaluation in a job's run directory."""
VIDEO_FILE = "eval.gif"
"""The evaluation rollout of a job's run directory."""


class TrainJobs(JobService):
    """The ``train`` stream and the run / policy artifacts of its jobs."""

    KIND = QUEUE_KIND

    settings: TrainerSettings
    """Service settings."""

    def run_dir(self, job_id: str) -> Path:
        """The job's run directory."""
        return self.store.path(ArtifactKind.RUNS, job_id)

    def policy_dir(self, job_id: str) -> Path:
        """The job's exported policy directory."""
        return self.store.path(ArtifactKind.POLICIES, job_id)

    def submit(self, request: TrainJobRequest) -> str:
        """Queue a job (idempotent on ``job_id``).

        Raises:
            InvalidInput: ``references`` outside the data roots or missing; a ``backend`` or
                ``device`` this server cannot run (``physics.check_backend``).
        """
        from services.trainer.physics import check_backend

        check_backend(request.backend, request.device)
        payload: dict[str, Any] = request.model_dump(exclude={"job_id"})
        if request.references is not None:
            path = resolve_data_path(self.settings, request.references, "references")
            if not path.is_dir():
                raise InvalidInput("references", f"{request.references} is not a directory")
            payload["references"] = str(path)
        return self.queue.submit(payload, job_id=request.job_id)

    def status(self, job_id: str) -> TrainJobStatus:
        """The job's status and latest training progress.

        Raises:
            KeyError: No such job.
        """
        state = self.queue.get(job_id)
        if state is None:
            raise KeyError(job_id)
        last = self.progress(job_id).last()
        done = state.status == JobStatus.SUCCEEDED and (self.policy_dir(job_id) / "policy.pt.json").is_file()
        evaluation = _read_json(self.run_dir(job_id) / EVAL_FILE) if done else None
        return TrainJobStatus(
            id=job_id,
            status=state.status,
            task=str(state.payload.get("task", "")),
            iterations=int(state.payload.get("iterations", 0)),
            iteration=last.get("iteration"),
            env_steps=int(last.get("env_steps", 0)),
            mean_reward=last.get("mean_reward"),
            success_ratio=last.get("success_ratio"),
            progress=state.progress,
            attempts=state.attempts,
            message=state.message,
            error=state.error,
            policy_url=f"/v1/jobs/{job_id}/policy" if done else None,
            evaluation=evaluation,
            video_url=f"/v1/jobs/{job_id}/video" if done and self.video_path(job_id).is_file() else None,
        )

    def progress(self, job_id: str) -> ProgressLog:
        """The job's ``progress.jsonl`` (written by ``train.train``)."""
        return progress_log(self.run_dir(job_id))

    def video_path(self, job_id: str) -> Path:
        """Where the job's evaluation rollout GIF is written."""
        return self.run_dir(job_id) / VIDEO_FILE

    def curve(self, job_id: str, max_points: int = 200) -> TrainCurve:
        """The job's learning curve, evenly subsampled to ``max_points`` (the last one kept).

        Raises:
            KeyError: No such job.
        """
        if self.queue.get(job_id) is None:
            raise KeyError(job_id)
        rows = self.progress(job_id).read()
        total = len(rows)
        fields = CurvePoint.model_fields
        points = [
            CurvePoint.model_validate({k: v for k, v in r.items() if k in fields})
            for r in subsample(rows, max_points)
        ]
        return TrainCurve(id=job_id, iterations=total, points=points)

    def get(self, job_id: str) -> JobState | None:
        """The raw queue state."""
        return self.queue.get(job_id)

    def cancel(self, job_id: str) -> bool:
        """Cancel a queued or running job (the worker stops at its next iteration).

        Raises:
            KeyError: No such job.
        """
        if self.queue.get(job_id) is None:
            raise KeyError(job_id)
        return self.queue.cancel(job_id)

    def policy_archive(self, job_id: str) -> bytes:
        """A zip of the exported policy directory.

        Raises:
            KeyError: No such job.
            FileNotFoundError: The job has no exported policy (yet).
        """
        if self.queue.get(job_id) is None:
            raise KeyError(job_id)
        directory = self.policy_dir(job_id)
        if not (directory / "policy.pt.json").is_file():
            raise FileNotFoundError(directory)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            for path in sorted(directory.iterdir()):
                if path.is_file():
                    zf.write(path, arcname=path.name)
        return buf.getvalue()


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return dict(json.loads(path.read_text()))
    except (OSError, ValueError):
        return None
