"""``dreamctl bench prior-server``: served ``/v1/samples`` under concurrency vs offline batched sampling.

Served arm: a real ``dreamctl serve prior`` process on this machine; ``clients`` concurrent
clients (asyncio + httpx) each send ``requests`` requests of ``samples`` samples with one
constraint (right wrist at one keyframe, a different target per client), one after another,
asking for ``.npz`` answers. Offline arm: after the server has stopped, the same rows (same texts,
constraints and per-row seeds) drawn in this process in one ``PriorPipeline.sample`` call. Both
arms are warmed up first (model load, first pass). Reported: request latency p50/p99 (client
side), samples/s of each arm and their ratio, and the served answers' Control L2 — on the robot
trajectory (forward kinematics, with ``--trajectories``) and on the decoded keypoints; the last line
printed is one JSON object with keys ``p50_ms``, ``p99_ms``, ``served_samples_per_s``,
``offline_samples_per_s``, ``ratio``, ``robot_control_l2_m`` (None without trajectories) and
``decoded_control_l2_m``. Without ``--trajectories`` the requests opt out of the default filters
(which would run F_post), so both arms measure the sampler alone.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["BenchConfig", "bench_prior_server", "request_body"]

ROOT = Path(__file__).resolve().parents[3]


@dataclass(frozen=True)
class BenchConfig:
    """Benchmark settings (the issue's defaults: 16 clients × 20 requests × 4 samples)."""

    checkpoint: str
    clients: int = 16
    requests: int = 20
    samples: int = 4
    length_s: float = 6.0
    guidance: str = "fast"
    trajectories: bool = False
    """Ask for trajectories (F_post in the served arm; the offline arm then runs F_post too)."""
    threads: int | None = None
    port: int = 0


def request_body(cfg: BenchConfig, client: int, k: int) -> dict[str, Any]:
    """Request ``k`` of ``client``: 4 samples, one right-wrist keyframe constraint."""
    frames = round(cfg.length_s * 20)
    key = min(frames - 1, int(frames * 0.6))
    y = -0.25 + 0.5 * client / max(cfg.clients - 1, 1)
    return {
        "text": "a person punches forward with the right hand",
        "length_s": cfg.length_s,
        "constraints": [{"keypoint": "right_wrist", "frames": [key], "xyz": [0.45, y, 1.1]}],
        "num_samples": cfg.samples,
        "seed": client * 10_000 + k,
        "guidance": cfg.guidance,
        "return": ["trajectory", "keypoints"] if cfg.trajectories else ["keypoints"],
        "default_filters": cfg.trajectories,
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start_server(cfg: BenchConfig, port: int, log: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "services.cli", "serve", "prior", "--checkpoint", cfg.checkpoint]
    cmd += ["--port", str(port), "--log-level", "warning"]
    if cfg.threads:
        cmd += ["--threads", str(cfg.threads)]
    env = os.environ | {"PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    with log.open("wb") as out:
        return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT)


async def _served(cfg: BenchConfig, base: str) -> tuple[list[float], float, dict[str, list[float]]]:
    import io

    import httpx

    timeout = httpx.Timeout(600.0)
    async with httpx.AsyncClient(base_url=base, timeout=timeout) as http:
        warm = await http.post("/v1/samples", json=request_body(cfg, 0, -1) | {"seed": 1})
        warm.raise_for_status()
        latencies: list[float] = []
        errors: dict[str, list[float]] = {"robot": [], "decoded": []}

        async def client(c: int) -> None:
            for k in range(cfg.requests):
                t0 = time.perf_counter()
                r = await http.post(
                    "/v1/samples", json=request_body(cfg, c, k), headers={"Accept": "application/x-npz"}
                )
                r.raise_for_status()
                latencies.append(time.perf_counter() - t0)
                with np.load(io.BytesIO(r.content)) as z:
                    errors["robot"].extend(z["constraint_error_m"].tolist())
                    errors["decoded"].extend(z["decoded_constraint_error_m"].tolist())

        t0 = time.perf_counter()
        await asyncio.gather(*(client(c) for c in range(cfg.clients)))
        return latencies, time.perf_counter() - t0, errors


def _wait_ready(base: str, proc: subprocess.Popen[bytes], log: Path, timeout_s: float = 300.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            if httpx.get(base + "/v1/models", timeout=2.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"server not ready after {timeout_s} s")


def _offline(cfg: BenchConfig, checkpoint: Path) -> float:
    """Seconds to draw every served row in one call (warmed up first)."""
    import torch

    from protos.api_prior import SampleRequest
    from services.prior.sampling.guidance import PRESETS
    from services.prior.sampling.pipeline import load_pipeline
    from services.prior.sampling.postprocess import features_to_trajectories
    from services.prior.sampling.serving import prepare, row_seed

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    pipe = load_pipeline(checkpoint)
    preps = [
        prepare(SampleRequest.model_validate(request_body(cfg, c, k)), "bench", cfg.samples)
        for c in range(cfg.clients)
        for k in range(cfg.requests)
    ]
    texts = [p.request.text for p in preps for _ in range(cfg.samples)]
    hint = torch.cat([p.hint[None].expand(cfg.samples, -1, -1, -1) for p in preps])
    mask = torch.cat([p.mask[None].expand(cfg.samples, -1, -1) for p in preps])
    gens = [
        torch.Generator().manual_seed(row_seed(p.request.seed, j)) for p in preps for j in range(cfg.samples)
    ]
    n, preset = preps[0].request.num_frames, PRESETS[cfg.guidance]
    warm = pipe.sample(texts[: cfg.samples], n, preset, hint[: cfg.samples], mask[: cfg.samples])
    h, m = hint.numpy(), mask.numpy()
    if cfg.trajectories:
        features_to_trajectories(
            warm.features.numpy(),
            warm.keypoints.numpy(),
            texts[: cfg.samples],
            hint=h[: cfg.samples],
            hint_mask=m[: cfg.samples],
        )
    t0 = time.perf_counter()
    out = pipe.sample(texts, n, preset, hint, mask, gens)
    if cfg.trajectories:
        features_to_trajectories(out.features.numpy(), out.keypoints.numpy(), texts, hint=h, hint_mask=m)
    return time.perf_counter() - t0


def bench_prior_server(cfg: BenchConfig) -> dict[str, float | None]:
    """Run both arms; print one JSON line per arm, then the summary line; returns the summary."""
    from services.common.artifacts import ArtifactStore
    from services.common.settings import load_settings
    from services.prior.api.model_registry import resolve_checkpoint
    from services.prior.config import PriorSettings

    _, checkpoint = resolve_checkpoint(
        ArtifactStore.from_settings(load_settings(PriorSettings)), cfg.checkpoint
    )
    port = cfg.port or _free_port()
    base = f"http://127.0.0.1:{port}"
    log = Path(os.environ.get("TMPDIR", "/tmp")) / f"dreamctl-bench-prior-server-{port}.log"
    proc = _start_server(BenchConfig(**{**asdict(cfg), "checkpoint": str(checkpoint)}), port, log)
    try:
        _wait_ready(base, proc, log)
        latencies, served_s, errors = asyncio.run(_served(cfg, base))
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    total = cfg.clients * cfg.requests * cfg.samples
    lat = np.array(latencies) * 1000
    robot = float(np.mean(errors["robot"])) if cfg.trajectories else None
    decoded = float(np.mean(errors["decoded"]))
    served = {
        "arm": "served",
        "robot_control_l2_m": robot,
        "decoded_control_l2_m": decoded,
        "clients": cfg.clients,
        "requests": cfg.clients * cfg.requests,
        "samples": total,
        "wall_s": served_s,
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "samples_per_s": total / served_s,
    }
    print(json.dumps(served), flush=True)
    offline_s = _offline(cfg, checkpoint)
    print(
        json.dumps(
            {"arm": "offline", "samples": total, "wall_s": offline_s, "samples_per_s": total / offline_s}
        ),
        flush=True,
    )
    served_rate = total / served_s
    summary = {
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "served_samples_per_s": served_rate,
        "offline_samples_per_s": total / offline_s,
        "ratio": served_rate / (total / offline_s),
        "robot_control_l2_m": robot,
        "decoded_control_l2_m": decoded,
    }
    print(json.dumps(summary), flush=True)
    return summary
