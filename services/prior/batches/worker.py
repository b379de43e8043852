"""The ``prior-batch`` job handler and the worker process that runs it (``dreamctl prior worker``).

A batch job repeats rounds (``services.prior.batches.rounds``) until ``count`` trajectories were accepted
or the sample budget is spent, then commits the batch artifact (``BatchesService.finalise``).
It starts after the last stored round, so a job re-claimed from a killed worker neither loses nor
repeats accepted trajectories; rounds are deterministic in (seed, round), so where a round is
drawn does not change what it holds. Any number of worker processes (on any machines sharing the
Redis and the artifact store) form the pool; each loads a checkpoint once and keeps it.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

from protos.api_prior import CreateBatchRequest
from protos.jobs import JobState
from services.common.queue import JobContext
from services.prior.batches.jobs import BatchesService, work_dir
from services.prior.config import PriorSettings

__all__ = ["BatchHandler", "enable_jax_cache", "run_worker"]

logger = logging.getLogger(__name__)


class BatchHandler:
    """``handler(job, ctx) -> result`` for ``services.common.queue.Worker`` on ``prior-batch``."""

    def __init__(self, service: BatchesService) -> None:
        self.service = service
        """Batch bookkeeping."""
        self._pipelines: dict[str, Any] = {}
        self._lock = threading.Lock()

    def pipeline(self, checkpoint: str) -> Any:
        """The loaded pipeline of a checkpoint directory (once per process)."""
        from services.prior.sampling.pipeline import load_pipeline

        with self._lock:
            if checkpoint not in self._pipelines:
                s = self.service.settings
                self._pipelines[checkpoint] = load_pipeline(
                    Path(checkpoint), device=s.device, mixed_precision=s.mixed_precision
                )
            return self._pipelines[checkpoint]

    def __call__(self, job: JobState, ctx: JobContext) -> dict[str, Any]:
        """Run (or resume) one batch."""
        from services.prior.batches.rounds import draw_round, read_rounds, write_round
        from services.prior.sampling.guidance import PRESETS
        from services.prior.tasks import get_task

        if (done := self.service.manifest(job.id)) is not None:
            return {"batch": job.id, "counts": done["counts"]}
        request = CreateBatchRequest.model_validate(job.payload["request"])
        template = get_task(request.task)
        T = request.num_frames or template.num_frames
        work = work_dir(self.service.store, job.id)
        stored = read_rounds(work)
        r = len(stored)
        sampled = sum(int(s["sampled"]) for s in stored)
        accepted = sum(int(s["accepted"]) for s in stored)
        if r:
            logger.info("batch %s: resuming after %d stored round(s) (%d accepted)", job.id, r, accepted)
        pipe = self.pipeline(str(job.payload["checkpoint"]))
        while accepted < request.count and sampled < request.budget:
            if ctx.cancelled():
                return {"batch": job.id, "cancelled": True, "rounds": r}
            n = min(request.round_size, request.budget - sampled)
            preset = PRESETS[request.guidance]
            result = draw_round(pipe, template, preset, request.seed, r, n, T, request.filters)
            write_round(work, result)
            sampled, accepted, r = sampled + n, accepted + len(result.accepted), r + 1
            logger.info(
                "batch %s round %d: %d/%d accepted (%s)", job.id, r, accepted, sampled, result.rejections
            )
            ctx.progress(
                min(1.0, accepted / request.count), f"{accepted}/{request.count} accepted of {sampled}"
            )
        manifest = self.service.finalise(job)
        return {"batch": job.id, "counts": manifest["counts"], "complete": manifest["complete"]}


def run_worker(settings: PriorSettings, max_jobs: int | None = None) -> int:
    """Serve the ``prior-batch`` stream until SIGTERM/SIGINT (or ``max_jobs``); returns jobs run."""
    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)
    enable_jax_cache(settings.compilation_cache)
    return BatchesService.serve(settings, BatchHandler, max_jobs=max_jobs)


def enable_jax_cache(directory: Path) -> None:
    """Point JAX's persistent compilation cache at ``directory`` (``PriorSettings.compilation_cache``).

    F_post and the post-optimisation then compile once per machine, not once per worker process.
    """
    import jax

    directory.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(directory))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
