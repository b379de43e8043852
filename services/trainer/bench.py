"""``dreamctl bench trainer``: our env's steps/s vs raw ``mj_step`` on the same model, and one PPO iteration.

For every (N envs, threads): our :class:`~services.trainer.env.G1TrackingEnv` stepped with a
random policy (rewards, observations, resets, randomisation included), then the reference: the
same compiled model and decimation, N ``MjData`` started from the env's states, stepped with
``mujoco.mj_step(model, data, nstep=decimation)`` under the same targets — in a Python loop on
one thread, or split over a thread pool of ``threads`` workers (``mj_step`` releases the GIL).
Both count environment (policy) steps per second. Last, the wall-clock of one PPO iteration
(rsl-rl, 24 steps per env) at the largest configuration. The last printed line is one JSON object.

With ``--backend mjx`` or ``warp`` (:func:`bench_backend`) it compares physics backends
instead: for every N, the MuJoCo env (on the last ``--threads`` entry's threads) and the other
backend's env on ``--device``, both full envs stepped with the same random policy: their env
steps/s, the other's first-step (compilation) time, and the parity figure: both envs built with
the same seed and randomisation, stepped with the same actions for :data:`PARITY_STEPS` policy
steps, the largest |Δqpos|, |Δqvel| and |Δreward| over them, the mean over steps of the joint
velocities' RMS difference (the test's figure: |Δqvel| peaks at foot impacts), and whether every
done flag agreed.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import torch

from protos.policy import CONTROL_HZ
from services.trainer.env import STATE_SPEC, EnvConfig, G1TrackingEnv
from services.trainer.physics import BackendName
from services.trainer.references import ReferenceBank, load_trajectories
from services.trainer.tasks import make_task

__all__ = ["PARITY_STEPS", "bench_backend", "bench_trainer", "parity_config"]

logger = logging.getLogger(__name__)

PARITY_STEPS = 50
"""Policy steps of the bench's parity figure (issue 18: ≥ 50, as the parity test)."""


def _default_references() -> Path:
    from services.common.demo_data import demo_dir

    return demo_dir() / "g1" / "whole_body_tracking" / "sub3_largebox_003_mj.npz"


def _ours(env: G1TrackingEnv, seconds: float, rng: np.random.Generator) -> float:
    n, steps = env.num_envs, 0
    actions = torch.from_numpy(rng.normal(0.0, 0.3, (n, env.num_actions)).astype(np.float32))
    env.step(actions)  # warm-up
    start = time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(actions)
        steps += 1
    return steps * n / (time.perf_counter() - start)


def _raw(env: G1TrackingEnv, threads: int, seconds: float) -> float:
    model, n, dec = env.scene.model, env.num_envs, env.env_cfg.decimation
    datas = []
    for i in range(n):
        d = mujoco.MjData(model)
        mujoco.mj_setState(model, d, env.state[i], STATE_SPEC)
        d.ctrl[:] = env.control[i, : model.nu]
        datas.append(d)
    chunks = [datas[k::threads] for k in range(threads)]

    def run(chunk: list[mujoco.MjData]) -> None:
        for d in chunk:
            mujoco.mj_step(model, d, nstep=dec)

    steps = 0
    with ThreadPoolExecutor(max_workers=threads) as pool:
        start = time.perf_counter()
        while time.perf_counter() - start < seconds:
            if threads == 1:
                run(datas)
            else:
                list(pool.map(run, chunks))
            steps += 1
        elapsed = time.perf_counter() - start
    return steps * n / elapsed


def _ppo_iteration_s(bank: ReferenceBank, num_envs: int, threads: int) -> float:
    import tempfile

    from services.trainer.train import RunnerConfig, train

    with tempfile.TemporaryDirectory() as tmp:
        times: list[float] = []
        cfg = RunnerConfig(num_steps_per_env=24, save_interval=10_000)
        train(
            make_task("punch"),
            bank,
            Path(tmp),
            iterations=2,
            num_envs=num_envs,
            env_cfg=EnvConfig(threads=threads),
            runner_cfg=cfg,
            on_progress=lambda p: times.append(p.iteration_s),
        )
    return times[-1]  # the second: no first-call warm-up


def bench_trainer(
    envs: list[int], threads: list[int], seconds: float = 2.0, references: Path | None = None
) -> dict[str, object]:
    """Print one line per configuration and a final JSON line; returns that JSON object."""
    torch.set_num_threads(1)
    bank = ReferenceBank.from_trajectories(load_trajectories(references or _default_references()), CONTROL_HZ)
    rng = np.random.default_rng(0)
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} CPUs, mujoco {mujoco.__version__}")
    print(f"{'envs':>6} {'threads':>7} {'ours steps/s':>13} {'raw steps/s':>12} {'ratio':>6}")
    last: dict[str, object] = {}
    for n in envs:
        for th in threads:
            env = G1TrackingEnv(make_task("punch"), bank, n, EnvConfig(threads=th), seed=0)
            try:
                ours = _ours(env, seconds, rng)
                raw = _raw(env, th, seconds)
            finally:
                env.close()
            print(f"{n:>6} {th:>7} {ours:>13.0f} {raw:>12.0f} {ours / raw:>6.2f}")
            last = {
                "envs": n,
                "threads": th,
                "ours_steps_per_s": round(ours, 1),
                "raw_steps_per_s": round(raw, 1),
            }
            last["ratio"] = round(ours / raw, 3)
    last["ppo_iter_s"] = round(_ppo_iteration_s(bank, int(last["envs"]), int(last["threads"])), 3)  # type: ignore[call-overload]
    print(json.dumps(last))
    return last


def parity_config() -> EnvConfig:
    """The env settings every backend parity comparison uses (this bench and the parity tests).

    Randomised worlds, uniform starts, and unclamped full-range targets — the scenario the
    tolerances were set on: with the gateway's clamps the test clips' first fall reaches a
    termination threshold with the pelvis 6 mm apart (float32 vs float64; world 0, step 44), and
    the comparison needs both backends to terminate the same worlds. The clamps run in shared
    NumPy code ahead of the backend, so the physics' parity does not depend on them.
    """
    return EnvConfig(
        randomize=True, adaptive_sampling=False, target_limit_factor=1.0, target_speed_factor=None
    )


def _parity(bank: ReferenceBank, backend: BackendName, device: str, steps: int) -> dict[str, object]:
    """Step a MuJoCo env and a ``backend`` env (2 worlds, same seed) with the same actions."""
    cfg = parity_config()
    ref = G1TrackingEnv(make_task("punch"), bank, 2, cfg, seed=1)
    other = G1TrackingEnv(make_task("punch"), bank, 2, replace(cfg, backend=backend, device=device), seed=1)
    g = torch.Generator().manual_seed(0)
    dq = dv = dr = 0.0
    vel_rms: list[float] = []
    agree = True
    nq = ref.nq
    try:
        for _ in range(steps):
            a = torch.randn(2, ref.num_actions, generator=g) * 0.3
            _, r0, d0, _ = ref.step(a)
            _, r1, d1, _ = other.step(a)
            diff = np.abs(ref.state - other.state)
            dq = max(dq, float(diff[:, 1 : 1 + nq].max()))
            dv = max(dv, float(diff[:, 1 + nq :].max()))
            vel_rms.append(float(np.sqrt((diff[:, 1 + nq + ref.scene.qvel_adr] ** 2).mean())))
            dr = max(dr, float((r0 - r1.cpu()).abs().max()))
            agree &= bool(torch.equal(d0, d1.cpu()))
    finally:
        ref.close()
        other.close()
    return {
        "parity_steps": steps,
        "parity_qpos_max": dq,
        "parity_qvel_max": dv,
        "parity_joint_vel_rms_mean": float(np.mean(vel_rms)),
        "parity_reward_max": dr,
        "parity_dones_agree": agree,
    }


def bench_backend(
    backend: BackendName,
    device: str,
    envs: list[int],
    threads: int = 1,
    seconds: float = 2.0,
    references: Path | None = None,
) -> dict[str, object]:
    """Env steps/s of the MuJoCo backend and ``backend`` at every N, and the parity figure.

    Prints one line per N and a final JSON line (the last N's figures and the parity); returns it.
    """
    torch.set_num_threads(1)
    bank = ReferenceBank.from_trajectories(load_trajectories(references or _default_references()), CONTROL_HZ)
    rng = np.random.default_rng(0)
    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} CPUs, mujoco {mujoco.__version__}, {backend} on {device}")
    print(f"{'envs':>6} {'mujoco steps/s':>15} {backend + ' steps/s':>13} {'ratio':>6} {'first step s':>12}")
    last: dict[str, object] = {}
    for n in envs:
        env = G1TrackingEnv(make_task("punch"), bank, n, EnvConfig(threads=threads), seed=0)
        try:
            ours = _ours(env, seconds, rng)
        finally:
            env.close()
        env = G1TrackingEnv(make_task("punch"), bank, n, EnvConfig(backend=backend, device=device), seed=0)
        try:
            start = time.perf_counter()
            env.step(torch.zeros(n, env.num_actions))  # compilation (or the persistent cache)
            first = time.perf_counter() - start
            other = _ours(env, seconds, rng)
        finally:
            env.close()
        print(f"{n:>6} {ours:>15.0f} {other:>13.0f} {other / ours:>6.2f} {first:>12.1f}")
        last = {
            "backend": backend,
            "device": device,
            "envs": n,
            "mujoco_threads": threads,
            "mujoco_steps_per_s": round(ours, 1),
            f"{backend}_steps_per_s": round(other, 1),
            "ratio": round(other / ours, 3),
            "first_step_s": round(first, 1),
        }
    last |= _parity(bank, backend, device, PARITY_STEPS)
    print(json.dumps(last))
    return last
