"""Run an autonomous policy on the MuJoCo sim robot through the gateway, and judge each run.

Each run is what a user with a robot does: start a gateway (``dreamctl gateway run``) and a sim
robot (``dreamctl sim-robot``) on a private Zenoh port, ``POST /v1/policies``, then
``POST /v1/control/start`` with a task command (the Punch target), and watch. The outcome is
measured from the robot's own state stream over Zenoh (:mod:`services.common.skill_check`): the
wrist-to-target distance in the goal window by forward kinematics of the measured joints, and the
pelvis tilt over the whole clip plus a hold. Only HTTP, Zenoh and subprocesses: no service code.

``dreamctl bench skill-robot --policy ARTIFACT --runs 10`` draws the targets uniformly from the
task's range (the prior template's, not the training batch's) and prints one JSON line per run and
a summary.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import zenoh

from protos.policy import METADATA_FILES, PolicyMetadata
from protos.robot import RobotKeys, decode_state
from services.common.settings import load_settings
from services.common.skill_check import SkillMonitor
from services.common.zenoh_auth import ensure_credentials, zenoh_credentials_dir

__all__ = [
    "PUNCH_TARGET_RANGE",
    "RobotRunError",
    "RunResult",
    "draw_targets",
    "run_on_sim_robot",
    "trained_ranges",
]

PUNCH_TARGET_RANGE: tuple[tuple[float, float], ...] = ((0.45, 0.55), (-0.2, 0.1), (0.95, 1.1))
"""The Punch target range of the paper's appendix (x, y, z in the start frame, m): the prior's
template draws from it; the robot runs draw from it too, not from the training batch."""


class RobotRunError(RuntimeError):
    """A run could not be carried out (a process died, the gateway refused)."""


@dataclass(frozen=True)
class RunResult:
    """One run: the command, the outcome and the gateway's last status."""

    target: list[float]
    outcome: dict[str, Any]
    status: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {"target": self.target, "outcome": self.outcome, "status": self.status}


def draw_targets(
    n: int, seed: int = 0, ranges: tuple[tuple[float, float], ...] = PUNCH_TARGET_RANGE
) -> np.ndarray:
    """(n, 3) targets uniform in ``ranges``."""
    rng = np.random.default_rng(seed)
    lo, hi = np.array([r[0] for r in ranges]), np.array([r[1] for r in ranges])
    return lo + rng.random((n, 3)) * (hi - lo)


def trained_ranges(policy_dir: Path) -> tuple[tuple[float, float], ...] | None:
    """The policy's declared target range (its ``task_command``), or None without one."""
    spec = _metadata(policy_dir).task_command
    if spec is None or spec.target_lower is None or spec.target_upper is None:
        return None
    return tuple((lo, hi) for lo, hi in zip(spec.target_lower, spec.target_upper, strict=True))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _check(resp: httpx.Response, what: str) -> dict[str, Any]:
    if resp.status_code >= 400:
        raise RobotRunError(f"{what}: HTTP {resp.status_code} {resp.text[:500]}")
    return dict(resp.json())


def _metadata(policy_dir: Path) -> PolicyMetadata:
    for name in METADATA_FILES.values():
        if (policy_dir / name).is_file():
            return PolicyMetadata.load(policy_dir / name)
    raise RobotRunError(f"no policy metadata in {policy_dir}")


def run_on_sim_robot(
    policy_dir: Path,
    target: list[float],
    log_dir: Path,
    home: Path | None = None,
    token: str | None = None,
    after_s: float = 5.0,
    video: Path | None = None,
    window_s: float = 0.5,
    load: dict[str, Any] | None = None,
) -> RunResult:
    """One run of an autonomous policy on a fresh sim robot, commanded with ``target``.

    Args:
        policy_dir: The policy artifact directory (loaded by the gateway with ``{"path": ...}``).
        target: (3,) the task command's target, start frame, m.
        log_dir: Where the gateway and sim robot logs go.
        home: ``DREAMCTL_HOME`` of the processes (default: inherited).
        token: API token of the gateway (when ``DREAMCTL_API_TOKEN`` is set).
        after_s: How long to keep watching after the skill's clock reaches its end, s.
        video: Render the sim robot's run into this ``.gif``.
        window_s: Half-width of the goal window, s (the trainer task's).
        load: Body of ``POST /v1/policies`` (default ``{"path": policy_dir}``; a trainer job's
            artifact: ``{"artifact_id": ...}``).

    Raises:
        RobotRunError: A process died or the gateway refused the policy or the command.
    """
    meta = _metadata(policy_dir)
    spec = meta.task_command
    if spec is None or not meta.autonomous:
        raise RobotRunError(f"{policy_dir} is not an autonomous policy with a task interface")
    zport, gport = _free_port(), _free_port()
    robot_id = f"run-{os.getpid()}-{zport}"
    env = dict(os.environ) | ({"DREAMCTL_HOME": str(home)} if home else {})
    if load is None:  # the gateway reads user-named paths only under its data roots: add this one
        roots = [r for r in env.get("DREAMCTL_DATA_ROOTS", "").split(":") if r]
        if not roots:
            roots = [str(Path(env.get("DREAMCTL_HOME", Path.home() / ".dreamctl")) / "data")]
        env["DREAMCTL_DATA_ROOTS"] = ":".join([*roots, str(policy_dir.resolve().parent)])
    base = [sys.executable, "-m", "services.cli"]
    gw_cmd = [*base, "gateway", "run", "--robot-id", robot_id, "--listen", f"tcp/127.0.0.1:{zport}"]
    gw_cmd += ["--host", "127.0.0.1", "--port", str(gport)]
    sim_cmd = [*base, "sim-robot", "--robot-id", robot_id, "--task", meta.task]
    mport = _free_port()  # our own listener: Zenoh peers do not forward through the gateway
    sim_cmd += ["--connect", f"tcp/127.0.0.1:{zport}", "--connect", f"tcp/127.0.0.1:{mport}"]
    sim_cmd += ["--hold-s", "2.0"]
    if video is not None:
        sim_cmd += ["--video", str(video)]
    monitor = SkillMonitor(goal_time_s=spec.goal_time_s or 0.0, window_s=window_s)
    horizon_s = spec.episode_s + after_s
    lock = threading.Lock()
    t0: list[float] = []

    def on_state(sample: zenoh.Sample) -> None:
        state = decode_state(sample.payload.to_bytes())
        with lock:
            t = time.monotonic() - t0[0] if t0 else -1.0
            if 0.0 <= t <= horizon_s:  # the run's own window, not the ramp-out after the stop
                monitor.add(t, state)

    # the gateway and the sim robot authenticate with <home>/zenoh (made here first, so both find
    # it); our listener checks the sim robot against the same dictionary, as the operator
    credentials = ensure_credentials(zenoh_credentials_dir(home or load_settings().home))
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{mport}"]))
    usrpwd = {"user": "operator", "password": credentials.password("operator")}
    conf.insert_json5(
        "transport/auth/usrpwd", json.dumps(usrpwd | {"dictionary_file": str(credentials.dictionary)})
    )
    session = zenoh.open(conf)
    sub = session.declare_subscriber(RobotKeys(robot_id).state, on_state)
    log_dir.mkdir(parents=True, exist_ok=True)
    logs = {n: (log_dir / f"{n}.log").open("wb") for n in ("gateway", "sim_robot")}
    procs = {"gateway": subprocess.Popen(gw_cmd, env=env, stdout=logs["gateway"], stderr=subprocess.STDOUT)}
    time.sleep(1.0)
    procs["sim_robot"] = subprocess.Popen(
        sim_cmd, env=env, stdout=logs["sim_robot"], stderr=subprocess.STDOUT
    )
    status: dict[str, Any] = {}
    try:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        with httpx.Client(base_url=f"http://127.0.0.1:{gport}", headers=headers, timeout=30.0) as http:
            _wait_healthy(http, procs, log_dir, 120.0)
            body = load or {"path": str(policy_dir)}
            _check(http.post("/v1/policies", json=body), "POST /v1/policies")
            deadline = time.monotonic() + 60.0
            while True:  # the loop needs fresh state from the sim robot before it starts
                resp = http.post("/v1/control/start", json={"command": {"target_pos": list(target)}})
                if resp.status_code == 200:
                    break
                if resp.status_code != 409 or time.monotonic() > deadline:
                    _check(resp, "POST /v1/control/start")
                time.sleep(0.5)
            while (status := _check(http.get("/v1/status"), "GET /v1/status"))["mode"] != "running":
                if status["mode"] not in ("ramp_in", "running"):
                    raise RobotRunError(f"the gateway left ramp-in for {status['mode']}: {status}")
                time.sleep(0.02)
            with lock:
                t0.append(time.monotonic())
            end = t0[0] + horizon_s
            while time.monotonic() < end:
                status = _check(http.get("/v1/status"), "GET /v1/status")
                time.sleep(min(1.0, max(0.05, end - time.monotonic())))
            status = _check(http.get("/v1/status"), "GET /v1/status")
            _check(http.post("/v1/control/stop"), "POST /v1/control/stop")
            time.sleep(1.0)
    finally:
        sub.undeclare()
        session.close()
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for name, proc in procs.items():
            try:
                proc.wait(timeout=600 if name == "sim_robot" else 30)
            except subprocess.TimeoutExpired:
                proc.kill()
        for f in logs.values():
            f.close()
    outcome = monitor.outcome().to_json()
    outcome["covered_s"] = horizon_s
    outcome["still_running"] = status.get("mode") == "running"
    return RunResult(target=[float(x) for x in target], outcome=outcome, status=status)


def _wait_healthy(
    http: httpx.Client, procs: dict[str, subprocess.Popen], log_dir: Path, limit_s: float
) -> None:
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline:
        for name, proc in procs.items():
            if proc.poll() is not None:
                raise RobotRunError(f"{name} exited with {proc.returncode} (see {log_dir / (name + '.log')})")
        try:
            if http.get("/healthz").status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    raise RobotRunError(f"the gateway was not healthy within {limit_s:.0f} s")
