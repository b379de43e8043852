"""The ``train`` job handler and the worker process that runs it (``dreamctl trainer worker``).

A job pulls its reference batch (a local directory, or the prior server's batch by id, cached),
trains in its run directory — resuming from the newest checkpoint when a previous attempt died —
reports progress every iteration, stops at the next iteration when cancelled, and exports the
policy into ``policies/<job id>/`` (written to a staging directory, then renamed into place).
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

from protos.errors import InvalidInput
from protos.jobs import JobState
from protos.policy import CONTROL_HZ
from services.common.artifacts import ArtifactKind
from services.common.queue import JobContext
from services.common.settings import load_settings
from services.trainer.config import TrainerSettings
from services.trainer.jobs import EVAL_FILE, TrainJobs

__all__ = ["TrainHandler", "run_worker"]

logger = logging.getLogger(__name__)


class TrainHandler:
    """``handler(job, ctx) -> result`` for :class:`services.common.queue.Worker`."""

    def __init__(self, jobs: TrainJobs, threads: int | None = None) -> None:
        """Bind the jobs service; ``threads`` physics threads per job (default: settings)."""
        self.jobs = jobs
        self.threads = threads or jobs.settings.threads

    def references(self, payload: dict[str, Any]) -> Path:
        """The job's reference directory (fetching a prior batch if needed)."""
        from services.trainer.prior_client import fetch_batch

        if payload.get("references"):
            return Path(payload["references"])
        s = self.jobs.settings
        cache = self.jobs.store.kind_dir(ArtifactKind.BATCHES)
        secret = s.api_read_token or s.api_token  # the prior reads its batches to either token
        token = secret.get_secret_value() if secret is not None else None
        return fetch_batch(s.prior_url, str(payload["batch_id"]), cache, s.http_timeout_s, token=token)

    def __call__(self, job: JobState, ctx: JobContext) -> dict[str, Any]:
        """Train (or resume) and export."""
        import torch

        from services.trainer.env import EnvConfig
        from services.trainer.export import export_policy
        from services.trainer.references import ReferenceBank, load_trajectories
        from services.trainer.tasks import make_task
        from services.trainer.train import Progress, RunnerConfig, TrainCancelled, train

        torch.set_num_threads(1)
        p, s = job.payload, self.jobs.settings
        task = make_task(str(p.get("task")))
        iterations = int(p["iterations"])
        root_hz = p.get("root_cutoff_hz")
        bank = ReferenceBank.from_trajectories(
            load_trajectories(self.references(p)),
            CONTROL_HZ,
            root_cutoff_hz=None if root_hz is None else float(root_hz),
        )
        goal: dict[str, Any] = {}
        if p.get("goal_focus") is not None:
            goal["goal_focus"] = float(p["goal_focus"])
        if p.get("goal_lead_s") is not None:
            goal["goal_lead_s"] = (float(p["goal_lead_s"][0]), float(p["goal_lead_s"][1]))
        if p.get("push_ramp_steps") is not None:
            goal["push_ramp_steps"] = int(p["push_ramp_steps"])
        if p.get("step_clamp_ramp_steps") is not None:
            start, end = p["step_clamp_ramp_steps"]
            goal["step_clamp_ramp_steps"] = (int(start), int(end))
        env_cfg = EnvConfig(
            threads=self.threads,
            mode=p.get("mode", "autonomous"),
            backend=p.get("backend", "mujoco"),
            device=str(p.get("device", "cpu")),
            **goal,
        )
        runner_cfg = RunnerConfig(
            num_steps_per_env=s.steps_per_env, save_interval=s.save_interval, seed=int(p.get("seed", 0))
        )

        def on_progress(pr: Progress) -> None:
            ok = "–" if pr.success_ratio is None else f"{pr.success_ratio:.2f}"
            message = f"iteration {pr.iteration + 1}/{iterations} reward {pr.mean_reward:.3f} success {ok}"
            ctx.progress(min(1.0, (pr.iteration + 1) / iterations) * 0.99, message)
            if ctx.cancelled():
                raise TrainCancelled(job.id)

        ctx.progress(0.0, f"training {task.name} on {bank.num_clips} clips (attempt {ctx.attempt})")
        try:
            runner = train(
                task,
                bank,
                self.jobs.run_dir(job.id),
                iterations,
                int(p["num_envs"]),
                env_cfg,
                runner_cfg,
                on_progress,
            )
        except TrainCancelled:
            logger.info("job %s cancelled", job.id)
            return {"cancelled": True}
        out = self.jobs.policy_dir(job.id)
        staging = out.with_name(f".staging-{out.name}")
        shutil.rmtree(staging, ignore_errors=True)
        meta = {
            "job_id": job.id,
            "iterations": iterations,
            "num_envs": int(p["num_envs"]),
            "seed": p.get("seed"),
        }
        export_policy(
            runner.alg.get_policy(),
            task,
            env_cfg,
            bank,
            staging,
            meta,
            reference=runner.env.export_reference(),
        )
        shutil.rmtree(out, ignore_errors=True)
        staging.rename(out)
        result: dict[str, Any] = {
            "policy": f"{ArtifactKind.POLICIES.value}/{job.id}",
            "iterations": iterations,
        }
        if int(p.get("eval_envs") or 0) > 0:
            result["evaluation"] = self._evaluate(job, ctx, task, bank, env_cfg)
        ctx.progress(1.0, "exported" + (" and evaluated" if "evaluation" in result else ""))
        return result

    def _evaluate(self, job: JobState, ctx: JobContext, task: Any, bank: Any, env_cfg: Any) -> dict[str, Any]:
        """Evaluate the exported policy; writes ``eval.json`` (and ``eval.gif``) into the run."""
        from services.common.render import RenderUnavailable
        from services.trainer.evaluate import evaluate_policy

        p = job.payload
        ctx.progress(0.99, f"evaluating over {p['eval_envs']} environments")
        lead = p.get("eval_start_lead_s")
        video = self.jobs.video_path(job.id) if p.get("video") else None
        start_lead_s = None if lead is None else float(lead)
        seed = int(p.get("seed", 0))
        policy_dir, envs = self.jobs.policy_dir(job.id), int(p["eval_envs"])
        try:
            res = evaluate_policy(
                policy_dir,
                task,
                bank,
                envs,
                seed=seed,
                env_cfg=env_cfg,
                start_lead_s=start_lead_s,
                video=video,
            )
        except RenderUnavailable as exc:  # no offscreen GL here: evaluate without the video
            logger.warning("job %s: no rollout video (%s)", job.id, exc)
            res = evaluate_policy(
                policy_dir, task, bank, envs, seed=seed, env_cfg=env_cfg, start_lead_s=start_lead_s
            )
        record = res.to_json()
        (self.jobs.run_dir(job.id) / EVAL_FILE).write_text(json.dumps(record) + "\n")
        return record


def run_worker(threads: int | None = None, settings: TrainerSettings | None = None) -> int:
    """Serve the ``train`` stream until SIGTERM/SIGINT; returns the number of jobs run."""
    settings = settings or load_settings(TrainerSettings)
    return TrainJobs.serve(
        settings, lambda jobs: TrainHandler(jobs, threads), permanent_errors=(InvalidInput,)
    )
