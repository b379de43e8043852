"""The demo's stages, each one HTTP conversation with a running service.

``dataset`` (retarget API) → ``prior`` (prior API: a training job) → ``batch`` (prior API: a
filtered Punch batch) → ``policy`` (trainer API: a PPO job with its evaluation) → ``robot`` (a
gateway and a MuJoCo sim robot over Zenoh, the policy loaded and started over the gateway's
HTTP API) → ``report``. Every request carries an idempotency key derived from the run id, so a
rerun of an interrupted demo re-attaches to the same dataset, jobs and batch and resumes where
they are; ``demo.json`` in the run directory keeps what each finished stage returned.
"""

from __future__ import annotations

import io
import json
import logging
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx

from protos.api_prior import batch_item_trajectory
from protos.errors import InvalidInput
from protos.trajectory import RobotTrajectory
from services.demo.config import DemoConfig
from services.demo.robot_runs import (
    PUNCH_TARGET_RANGE,
    RobotRunError,
    draw_targets,
    run_on_sim_robot,
    trained_ranges,
)

__all__ = ["STAGES", "DemoError", "DemoRun", "Endpoints"]

logger = logging.getLogger(__name__)

STAGES: tuple[str, ...] = ("dataset", "prior", "batch", "policy", "robot", "report")
"""Stage names, in order."""

_FINAL = {"succeeded", "failed", "dead", "cancelled"}


class DemoError(RuntimeError):
    """A stage could not finish (a service answered with an error or a job failed)."""


@dataclass(frozen=True)
class Endpoints:
    """Where the services listen and the API token (None: open)."""

    retarget: str
    prior: str
    trainer: str
    token: str | None = None

    def client(self, base: str, timeout_s: float = 60.0) -> httpx.Client:
        """An HTTP client for one service."""
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        return httpx.Client(base_url=base, headers=headers, timeout=timeout_s)


@dataclass
class StageRecord:
    """What a stage returned and how long it took."""

    wall_s: float = 0.0
    data: dict[str, Any] = field(default_factory=dict)


def _check(resp: httpx.Response, what: str) -> dict[str, Any]:
    if resp.status_code >= 400:
        raise DemoError(f"{what}: HTTP {resp.status_code} {resp.text[:500]}")
    return dict(resp.json())


class DemoRun:
    """One demo run in ``<home>/runs/demo-<run_id>/``."""

    def __init__(
        self,
        cfg: DemoConfig,
        home: Path,
        run_id: str,
        endpoints: Endpoints,
        say: Callable[[str], None] = print,
        poll_s: float = 2.0,
        say_every_s: float = 10.0,
    ) -> None:
        """Bind the run directory (created) and load what earlier attempts finished."""
        self.cfg, self.home, self.run_id, self.ep = cfg, home, run_id, endpoints
        self.dir = home / "runs" / f"demo-{run_id}"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.say_fn, self.poll_s, self.say_every_s = say, poll_s, say_every_s
        self.state_path = self.dir / "demo.json"
        config = json.loads(json.dumps(asdict(cfg)))  # as it reads back from demo.json
        self.state: dict[str, Any] = {"run_id": run_id, "config": config, "stages": {}}
        if self.state_path.is_file():
            saved = json.loads(self.state_path.read_text())
            if saved.get("config") == self.state["config"]:
                self.state = saved
            else:  # a different config: stages are redone (the services still dedupe by key)
                self.say("config changed since the last attempt: every stage is re-checked")
        self.t0 = time.monotonic()

    # ------------------------------------------------------------------ plumbing

    def say(self, text: str) -> None:
        """One progress line, with the run's elapsed time."""
        m, s = divmod(int(time.monotonic() - getattr(self, "t0", time.monotonic())), 60)
        self.say_fn(f"[demo {m:02d}:{s:02d}] {text}")

    def _save(self) -> None:
        tmp = self.state_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.state, indent=2, default=str) + "\n")
        tmp.replace(self.state_path)

    def stage(self, name: str) -> dict[str, Any] | None:
        """The saved result of a finished stage, or None."""
        rec = self.state["stages"].get(name)
        return None if rec is None else dict(rec["data"])

    def _poll(
        self,
        get: Callable[[], dict[str, Any]],
        line: Callable[[dict[str, Any]], str],
        final: Callable[[dict], bool],
    ) -> dict[str, Any]:
        last, last_status, said = "", None, 0.0
        while True:
            status = get()
            text = line(status)
            # a line when the job's state changes, else at most one every `say_every_s`
            changed = status.get("status") != last_status
            if text != last and (changed or time.monotonic() - said >= self.say_every_s or final(status)):
                self.say(text)
                last, last_status, said = text, status.get("status"), time.monotonic()
            if final(status):
                return status
            time.sleep(self.poll_s)

    def run(self, only: tuple[str, ...] = STAGES) -> Path:
        """Run (or resume) every stage in ``only``; returns the report path."""
        steps: dict[str, Callable[[], dict[str, Any]]] = {
            "dataset": self.dataset,
            "prior": self.prior,
            "batch": self.batch,
            "policy": self.policy,
            "robot": self.robot,
            "report": self.report,
        }
        for i, name in enumerate(STAGES):
            if name not in only:
                continue
            if name != "report" and self.stage(name) is not None:
                self.say(f"{i + 1}/{len(STAGES)} {name}: done in an earlier attempt")
                continue
            self.say(f"{i + 1}/{len(STAGES)} {name}")
            start = time.monotonic()
            data = steps[name]()
            self.state["stages"][name] = asdict(StageRecord(time.monotonic() - start, data))
            self._save()
        return self.dir / "report.html"

    # ------------------------------------------------------------------ stages

    def dataset(self) -> dict[str, Any]:
        """Build the robot-space dataset from the demo sources (retarget API)."""
        body = {
            "name": f"demo-{self.run_id}",
            "sources": self.cfg.sources,
            "options": self.cfg.dataset_options,
        }
        with self.ep.client(self.ep.retarget) as http:
            created = _check(http.post("/v1/datasets", json=body), "POST /v1/datasets")
            did = created["id"]

            def line(s: dict[str, Any]) -> str:
                p, c = s["progress"], s["counts"]
                return f"dataset {did}: {s['status']} {p['done']}/{p['total']} items, {c['clips']} clips"

            status = self._poll(
                lambda: _check(http.get(f"/v1/datasets/{did}"), "GET /v1/datasets"),
                line,
                lambda s: s["status"] in ("succeeded", "failed"),
            )
        if status["status"] != "succeeded" or status["counts"]["windows"] == 0:
            raise DemoError(
                f"dataset {did} {status['status']}: {status.get('error') or 'no training windows'}"
            )
        return {"id": did, "status": status}

    def prior(self) -> dict[str, Any]:
        """Train the demo prior on the dataset (prior API training job)."""
        ds = self.stage("dataset") or self.dataset()
        body: dict[str, Any] = {
            "dataset": ds["id"],
            "model": f"demo-{self.run_id}",
            "preset": self.cfg.prior_preset,
            "seed": self.cfg.seed,
            "job_id": f"demo-{self.run_id}-prior",
        }
        if self.cfg.prior_steps is not None:
            body["steps"] = self.cfg.prior_steps
        with self.ep.client(self.ep.prior) as http:
            job = _check(http.post("/v1/trainings", json=body), "POST /v1/trainings")
            jid = job["id"]

            def line(s: dict[str, Any]) -> str:
                loss = "–" if s.get("loss") is None else f"{s['loss']:.4f}"
                step = f"{s.get('step') or 0}/{s.get('steps')}"
                return f"prior {s['model']}: {s['status']} step {step} loss {loss}"

            status = self._poll(
                lambda: _check(http.get(f"/v1/trainings/{jid}"), "GET /v1/trainings"),
                line,
                lambda s: s["status"] in _FINAL,
            )
            if status["status"] != "succeeded":
                raise DemoError(f"prior training {jid} {status['status']}: {status.get('error')}")
            models = _check(http.get("/v1/models"), "GET /v1/models")
        return {"id": jid, "model": status["model"], "status": status, "models": models}

    def batch(self) -> dict[str, Any]:
        """Draw a filtered reference batch for the task from the new prior (prior API)."""
        model = (self.stage("prior") or self.prior())["model"]
        body: dict[str, Any] = {
            "task": self.cfg.task,
            "count": self.cfg.batch_count,
            "seed": self.cfg.seed,
            "model": model,
            "max_samples": self.cfg.batch_max_samples,
        }
        if self.cfg.batch_filters is not None:
            body["filters"] = self.cfg.batch_filters
        with self.ep.client(self.ep.prior) as http:
            created = _check(http.post("/v1/batches", json=body), "POST /v1/batches")
            bid = created["id"]

            def line(s: dict[str, Any]) -> str:
                rate = "–" if s.get("acceptance_rate") is None else f"{s['acceptance_rate']:.2f}"
                return (
                    f"batch {bid}: {s['status']} accepted {s['accepted']}/{s['count']}, "
                    f"sampled {s['sampled']}/{s['budget']} (acceptance {rate})"
                )

            status = self._poll(
                lambda: _check(http.get(f"/v1/batches/{bid}"), "GET /v1/batches"),
                line,
                lambda s: s["status"] in _FINAL,
            )
            if status["status"] != "succeeded" or status["accepted"] == 0:
                raise DemoError(f"batch {bid} {status['status']} with {status['accepted']} accepted")
            page = _check(
                http.get(f"/v1/batches/{bid}/trajectories", params={"limit": 1}), "GET trajectories"
            )
        sample = batch_item_trajectory(page["items"][0], "batch.items.0")
        sample.save(self.dir / "reference.npz")
        gif = self._render(sample, self.dir / "reference.gif")
        return {"id": bid, "model": model, "status": status, "reference_gif": gif, "text": sample.text}

    def policy(self) -> dict[str, Any]:
        """Train the task policy on the batch, evaluate it (trainer API job)."""
        bid = (self.stage("batch") or self.batch())["id"]
        cfg = self.cfg
        jid = f"demo-{self.run_id}-{cfg.task}"
        body = {
            "task": cfg.task,
            "batch_id": bid,
            "iterations": cfg.rl_iterations,
            "num_envs": cfg.rl_num_envs,
            "seed": cfg.seed,
            "job_id": jid,
            "eval_envs": cfg.eval_envs,
            "video": True,
        }
        if cfg.goal_focus is not None:
            body["goal_focus"] = cfg.goal_focus
        if cfg.goal_lead_s is not None:
            body["goal_lead_s"] = list(cfg.goal_lead_s)
        if cfg.eval_start_lead_s is not None:
            body["eval_start_lead_s"] = cfg.eval_start_lead_s
        with self.ep.client(self.ep.trainer) as http:
            _check(http.post("/v1/jobs", json=body), "POST /v1/jobs")

            def line(s: dict[str, Any]) -> str:
                return f"policy {jid}: {s['status']} {s.get('message') or ''}".rstrip()

            status = self._poll(
                lambda: _check(http.get(f"/v1/jobs/{jid}"), "GET /v1/jobs"),
                line,
                lambda s: s["status"] in _FINAL,
            )
            if status["status"] != "succeeded":
                raise DemoError(f"training job {jid} {status['status']}: {status.get('error')}")
            curve = _check(http.get(f"/v1/jobs/{jid}/curve", params={"max_points": 200}), "GET curve")
            archive = http.get(f"/v1/jobs/{jid}/policy")
            if archive.status_code != 200:
                raise DemoError(f"GET /v1/jobs/{jid}/policy: HTTP {archive.status_code}")
            zipfile.ZipFile(io.BytesIO(archive.content)).extractall(self.dir / "policy")
            video = None
            if status.get("video_url"):
                resp = http.get(status["video_url"])
                if resp.status_code == 200:
                    (self.dir / "policy_eval.gif").write_bytes(resp.content)
                    video = "policy_eval.gif"
        return {
            "id": jid,
            "status": status,
            "curve": curve,
            "evaluation": status.get("evaluation"),
            "eval_gif": video,
        }

    def robot(self) -> dict[str, Any]:
        """Run the autonomous policy on a MuJoCo sim robot through a gateway, from a task command.

        The command's target is drawn from the task's range, not taken from the training batch;
        the outcome (did the punch land, did the robot stay upright) is measured from the robot's
        own state stream (``services.demo.robot_runs``).
        """
        jid = (self.stage("policy") or self.policy())["id"]
        trained = trained_ranges(self.dir / "policy") or PUNCH_TARGET_RANGE
        both = tuple(
            (max(a[0], b[0]), min(a[1], b[1])) for a, b in zip(PUNCH_TARGET_RANGE, trained, strict=True)
        )
        if any(lo > hi for lo, hi in both):  # a batch far from the appendix's range (the smoke preset)
            both = trained
        target = [float(x) for x in draw_targets(1, seed=self.cfg.seed + 1000, ranges=both)[0]]
        gif = self.dir / "sim_robot.gif"
        gif.unlink(missing_ok=True)
        self.say(f"robot: punch target {[round(x, 3) for x in target]} (drawn from the task's range)")
        try:
            result = run_on_sim_robot(
                self.dir / "policy",
                target,
                self.dir,
                home=self.home,
                token=self.ep.token,
                after_s=self.cfg.robot_extra_s,
                video=gif,
                load={"artifact_id": jid},
            )
        except RobotRunError as exc:
            raise DemoError(str(exc)) from None
        out = result.outcome
        err = out["min_wrist_error_m"]
        self.say(
            f"robot: punch {'landed' if out['success'] else 'missed'} "
            f"(wrist error {'–' if err is None else f'{err:.3f} m'}), "
            f"{'upright' if out['upright'] else 'fell'} over {out['covered_s']:.1f} s"
        )
        return {
            "policy": jid,
            "run_s": out["covered_s"],
            "target": result.target,
            "outcome": out,
            "status": result.status,
            "sim_gif": gif.name if gif.is_file() else None,
        }

    def report(self) -> dict[str, Any]:
        """Write ``report.html`` from every stage's record."""
        from services.demo.report import write_report

        path = write_report(self.dir, self.state)
        self.say(f"report: {path}")
        return {"path": str(path)}

    # ------------------------------------------------------------------ helpers

    def _render(self, traj: RobotTrajectory, path: Path) -> str | None:
        from services.common.render import RenderUnavailable, render_trajectory_gif

        try:
            render_trajectory_gif(traj, path, fps=self.cfg.gif_fps, size=self.cfg.gif_size)
        except (RenderUnavailable, InvalidInput) as exc:
            self.say(f"no GIF of {path.name}: {exc}")
            return None
        return path.name
