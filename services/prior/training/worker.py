"""The ``prior-train`` job handler and its worker process (``dreamctl prior train-worker``).

A job loads the ``train`` split of its dataset, trains (``services.prior.training.loop.train``) into its
run's ``checkpoint/`` — resuming from it when an earlier attempt died, so the step count
continues — appends a ``progress.jsonl`` line every ``max(1, steps // 500)`` steps, saves on the
preset's step interval and every ``train_save_every_s``, saves and stops when cancelled, and
finally commits ``<home>/checkpoints/<model>/`` (``TrainingsService.commit``). A dataset that
cannot be read or has no training windows fails the job at once (``InvalidInput``), without retry.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from protos.errors import InvalidInput
from protos.jobs import JobState
from protos.motion import FEATURE_DIM
from services.common.artifacts import ArtifactKind
from services.common.queue import JobContext
from services.prior.config import PriorSettings
from services.prior.training.jobs import COMMITTED_FILES, ProgressLog, TrainingsService

if TYPE_CHECKING:
    from services.prior.training.data import MotionClip
    from services.prior.training.loop import StepAction

__all__ = ["PROGRESS_LINES", "ProgressReporter", "TrainingHandler", "load_dataset", "run_train_worker"]

logger = logging.getLogger(__name__)

PROGRESS_LINES = 500
"""About how many progress lines a training writes (one every ``max(1, steps // 500)`` steps)."""


def load_dataset(
    path: Path, name: str
) -> tuple[dict[str, list[MotionClip]], dict[str, float], np.ndarray, np.ndarray]:
    """The ``train`` split of a robot-space dataset as a one-dataset mixture.

    Raises:
        InvalidInput: naming ``dataset``: unreadable, no training windows, or bad statistics.
    """
    from services.prior.training.data import load_mixture

    try:
        datasets, weights, mean, std = load_mixture([str(path)], split="train")
    except (ValueError, OSError, KeyError, TypeError) as exc:
        reason = exc.reason if isinstance(exc, InvalidInput) else f"{type(exc).__name__}: {exc}"
        raise InvalidInput("dataset", f"{name!r} is not a readable robot-space dataset ({reason})") from None
    if not any(datasets.values()):
        raise InvalidInput("dataset", f"{name!r} has no windows in its train split")
    mean, std = np.asarray(mean, np.float32), np.asarray(std, np.float32)
    if mean.shape != (FEATURE_DIM,) or std.shape != (FEATURE_DIM,):
        shapes = f"{mean.shape}/{std.shape}"
        raise InvalidInput("dataset", f"{name!r}: stats.npz mean/std are {shapes}, not ({FEATURE_DIM},)")
    if not (np.isfinite(mean).all() and np.isfinite(std).all() and (std > 0).all()):
        raise InvalidInput("dataset", f"{name!r}: stats.npz holds a non-finite mean or a std ≤ 0")
    return datasets, weights, mean, std


class ProgressReporter:
    """The ``on_step`` hook of one attempt: progress lines, queue progress, timed saves, cancel.

    Args:
        ctx: The job's context (progress, cancellation).
        log: The job's progress log.
        steps: Steps in all.
        checkpoint_every: The training's step interval of saves (resets the save timer).
        attempt: Attempt number, recorded in each line.
        elapsed_s: Training time of earlier attempts, s (the last kept line's).
        save_every_s: Ask for a checkpoint when none was saved for this long, s.
        poll_s: Report progress and check for cancellation this often, s.
    """

    def __init__(
        self,
        ctx: JobContext,
        log: ProgressLog,
        steps: int,
        checkpoint_every: int,
        attempt: int,
        elapsed_s: float,
        save_every_s: float,
        poll_s: float,
    ) -> None:
        self.ctx, self.log, self.steps, self.attempt = ctx, log, steps, attempt
        self.checkpoint_every, self.save_every_s, self.poll_s = checkpoint_every, save_every_s, poll_s
        self.every = max(1, steps // PROGRESS_LINES)
        """Steps per progress line."""
        self._elapsed0 = elapsed_s
        self._t0 = self._saved = self._polled = time.monotonic()
        self._losses: list[float] = []

    def __call__(self, step: int, loss: float) -> StepAction | None:
        """Record a step; ``"stop"`` when cancelled, ``"save"`` when the save timer ran out."""
        now = time.monotonic()
        self._losses.append(loss)
        action: StepAction | None = None
        if now - self._polled >= self.poll_s or step == self.steps:
            self._polled = now
            self.ctx.progress(min(0.99, step / self.steps), f"step {step}/{self.steps} loss {loss:.4f}")
            if self.ctx.cancelled():
                action = "stop"
        if step % self.checkpoint_every == 0:
            self._saved = now
        elif action is None and now - self._saved >= self.save_every_s:
            self._saved, action = now, "save"
        if step % self.every == 0 or step == self.steps or action == "stop":  # a stop's step is the last
            self.log.append(
                {
                    "step": step,
                    "loss": float(np.mean(self._losses)),
                    "time": time.time(),
                    "elapsed_s": round(self._elapsed0 + now - self._t0, 3),
                    "attempt": self.attempt,
                }
            )
            self._losses.clear()
        return action


def _summary(lines: list[dict[str, Any]]) -> dict[str, float]:
    """``loss_first``, ``loss_last`` and ``steps_per_s`` over every attempt's progress lines."""
    if not lines:
        return {}
    elapsed = float(lines[-1]["elapsed_s"])
    metrics = {"loss_first": float(lines[0]["loss"]), "loss_last": float(lines[-1]["loss"])}
    if elapsed > 0:
        metrics["steps_per_s"] = round(int(lines[-1]["step"]) / elapsed, 3)
    return metrics


class TrainingHandler:
    """``handler(job, ctx) -> result`` for ``services.common.queue.Worker`` on ``prior-train``."""

    def __init__(self, service: TrainingsService) -> None:
        self.service = service
        """Training bookkeeping."""

    def __call__(self, job: JobState, ctx: JobContext) -> dict[str, Any]:
        """Train (or resume) one prior and commit it."""
        from services.prior.training.loop import TRAIN_PRESETS, train

        s, p = self.service.settings, job.payload
        model = str(p["model"])
        final = self.service.model_dir(model)
        if final.exists():  # an earlier attempt committed it and lost its worker (else: a clash, failed)
            self.service.committed(job.id, model)
            return self._result(model)
        cfg = replace(
            TRAIN_PRESETS[str(p["preset"])],
            steps=int(p["steps"]),
            batch_size=int(p["batch_size"]),
            checkpoint_every=int(p["checkpoint_every"]),
            seed=int(p["seed"]),
            threads=s.torch_threads,
        )
        dataset = str(p["dataset"])
        ctx.progress(0.0, f"loading dataset {dataset}")
        datasets, weights, mean, std = load_dataset(self.service.dataset_dir(dataset), dataset)
        run = self.service.run_dir(job.id)
        checkpoint = run / "checkpoint"
        start = _checkpoint_step(checkpoint)
        log = self.service.progress(job.id)
        kept = log.keep_until(start)
        if start:
            logger.info("training %s: resuming at step %d (attempt %d)", job.id, start, ctx.attempt)
        reporter = ProgressReporter(
            ctx,
            log,
            cfg.steps,
            cfg.checkpoint_every,
            ctx.attempt,
            float(kept[-1]["elapsed_s"]) if kept else 0.0,
            s.train_save_every_s,
            s.train_cancel_poll_s,
        )
        ctx.progress(min(0.99, start / cfg.steps), f"training from step {start}/{cfg.steps}")
        result = train(
            checkpoint,
            datasets,
            weights,
            mean,
            std,
            cfg,
            progress=False,
            on_step=reporter,
            device=s.device,
            mixed_precision=s.mixed_precision,
        )
        if result.stopped:
            logger.info("training %s cancelled (or taken over) at step %d", job.id, result.step)
            return {"cancelled": True, "step": result.step}
        record = {
            "dataset": p["dataset"],
            "preset": p["preset"],
            "steps": cfg.steps,
            "batch_size": cfg.batch_size,
            "seed": cfg.seed,
            "metrics": _summary(log.read()),
        }
        self.service.commit(job.id, model, checkpoint, record)
        for name in (*COMMITTED_FILES, "optim.safetensors", "optim.json"):  # tb/ and progress stay
            (checkpoint / name).unlink(missing_ok=True)
        ctx.progress(1.0, f"committed checkpoint {model}")
        return self._result(model)

    def _result(self, model: str) -> dict[str, Any]:
        """The job's result, from the committed checkpoint's ``training.json``."""
        record = json.loads((self.service.model_dir(model) / "training.json").read_text())
        return {
            "model": model,
            "checkpoint": f"{ArtifactKind.CHECKPOINTS.value}/{model}",
            "steps": record["steps"],
            "metrics": record["metrics"],
        }


def _checkpoint_step(checkpoint: Path) -> int:
    """Step of the run's saved checkpoint (0 when there is none)."""
    try:
        return int(json.loads((checkpoint / "config.json").read_text())["step"])
    except (OSError, ValueError, KeyError):
        return 0


def run_train_worker(settings: PriorSettings, max_jobs: int | None = None) -> int:
    """Serve the ``prior-train`` stream until SIGTERM/SIGINT (or ``max_jobs``); returns jobs run."""
    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)
    return TrainingsService.serve(settings, TrainingHandler, max_jobs=max_jobs)
