"""``dreamctl bench bridge``: gateway → Zenoh → bridge → DDS → sim robot, against gateway → Zenoh → sim robot.

Both chains run in the same invocation, one after the other (so they do not compete for the
CPU), each for ``duration_s`` of policy control with the same freshly initialised rsl-rl
policy, the harnessed sim robot at ``physics_hz`` (state at the same rate) and the gateway in
this process:

- **bridge chain**: ``dreamctl sim-robot --dds`` on a private DDS domain on loopback, and
  ``dreamctl robot-bridge unitree --latency-tag`` publishing ``LowCmd_`` at ``publish_hz``;
- **Zenoh-only chain**: ``dreamctl sim-robot`` (the reference, as in ``bench gateway``).

Figures (bridge chain first; the same with a ``zenoh_`` prefix for the reference):
``latency_p50_ms`` / ``latency_p99_ms``: send time of a state at the sim robot → receive time
there of the first motor command computed from it (one clock, the robot's); ``rate_hz``: distinct
gateway commands per second arriving at the robot (for the reference: the gateway's loop rate,
whose commands the robot counts as ``dropped`` when lost); ``crc_errors``: commands (and, on the
bridge, states) failing their CRC; ``dropped``: states lost before the gateway + commands lost
before the robot, on every hop.
"""

from __future__ import annotations

import json
import logging
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from protos.embodiment import g1
from protos.errors import InvalidInput
from protos.policy import default_metadata
from services.common.policy_export import build_rsl_rl_actor, export_rsl_rl_actor
from services.robot_gateway.bench import _wait_start, free_port
from services.robot_gateway.config import GatewaySettings
from services.robot_gateway.dds_io import MAX_DOMAIN_ID
from services.robot_gateway.service import open_gateway

__all__ = ["MIN_DURATION_S", "run_bridge_benchmark"]

logger = logging.getLogger(__name__)

MIN_DURATION_S = 5.0
"""Shortest run accepted per chain, s (the issue's figure is 60 s, the default)."""
_RAMP_IN_S, _MARGIN_S, _START_S = 1.0, 4.0, 60.0


def _gateway_run(settings: GatewaySettings, policy: Path, duration_s: float) -> dict[str, Any]:
    with open_gateway(settings) as gateway:
        gateway.load_policy(policy)
        _wait_start(gateway, timeout_s=_START_S)
        time.sleep(_RAMP_IN_S + 0.5)
        gateway.scheduler.stats.reset()
        missed0, t0 = gateway.watchdog.missed, time.monotonic()
        time.sleep(duration_s)
        stats, status = gateway.scheduler.stats, gateway.status()
        return {
            "ticks": stats.ticks,
            "loop_hz": stats.ticks / (time.monotonic() - t0),
            "overruns": stats.overruns,
            "states_missed": gateway.watchdog.missed - missed0,
            "mode": status.mode,
            "events": [e.model_dump() for e in status.safety_events[-3:]],
        }


def _cpu_pct(proc: subprocess.Popen[bytes]) -> float:
    """Average CPU use of a child over its life so far, % of one core (psutil)."""
    import psutil

    p = psutil.Process(proc.pid)
    times = p.cpu_times()
    return 100.0 * (times.user + times.system) / max(time.time() - p.create_time(), 1e-9)


def _stop(procs: list[subprocess.Popen[bytes]], timeout_s: float) -> None:
    for proc in procs:
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.terminate()
            proc.wait(timeout=10)


def _zenoh_chain(tmp: Path, policy: Path, duration_s: float, physics_hz: float) -> dict[str, Any]:
    robot_id, port = f"bench-z{os.getpid()}", free_port()
    total = duration_s + _RAMP_IN_S + _MARGIN_S + _START_S
    stats_path = tmp / "sim_zenoh.json"
    sim = subprocess.Popen(
        [
            *(sys.executable, "-m", "services.cli", "sim-robot", "--robot-id", robot_id, "--harness"),
            *("--listen", f"tcp/127.0.0.1:{port}", "--physics-hz", str(physics_hz)),
            *("--state-hz", str(physics_hz), "--duration", str(total), "--stats-out", str(stats_path)),
        ],
        env=os.environ | {"DREAMCTL_HOME": str(tmp)},  # the gateway's Zenoh credentials (home=tmp)
    )
    settings = GatewaySettings(
        robot_id=robot_id,
        zenoh_connect=[f"tcp/127.0.0.1:{port}"],
        ramp_in_s=_RAMP_IN_S,
        stats_window=round(duration_s * 60),
        home=tmp,
    )
    cpu: dict[str, float] = {}
    try:
        gw = _gateway_run(settings, policy, duration_s)
        cpu["sim"] = _cpu_pct(sim)
    finally:
        sim.terminate()
        _stop([sim], 30.0)
    robot = json.loads(stats_path.read_text())
    return {
        "latency_p50_ms": robot["latency_p50_ms"],
        "latency_p99_ms": robot["latency_p99_ms"],
        "rate_hz": gw["loop_hz"],
        "crc_errors": int(robot["command_decode_errors"].get("crc", 0)),
        "dropped": int(gw["states_missed"] + robot["commands_missed"]),
        "gateway": gw,
        "robot": robot,
        "cpu": cpu,
    }


def _bridge_chain(
    tmp: Path, policy: Path, duration_s: float, physics_hz: float, publish_hz: float
) -> dict[str, Any]:
    robot_id, port = f"bench-b{os.getpid()}", free_port()
    domain = random.SystemRandom().randint(1, MAX_DOMAIN_ID)
    dds = ("--dds-domain", str(domain), "--dds-interface", "lo")
    sim_path, bridge_path = tmp / "sim_dds.json", tmp / "bridge.json"
    cli = (sys.executable, "-m", "services.cli")
    sim = subprocess.Popen(
        [
            *cli,
            *("sim-robot", "--dds", *dds, "--harness", "--physics-hz", str(physics_hz)),
            *("--state-hz", str(physics_hz), "--stats-out", str(sim_path)),
        ]
    )
    bridge = subprocess.Popen(
        [
            *cli,
            *("robot-bridge", "unitree", "--robot-id", robot_id, *dds, "--listen", f"tcp/127.0.0.1:{port}"),
            *("--publish-hz", str(publish_hz), "--latency-tag", "--stats-out", str(bridge_path)),
        ],
        env=os.environ | {"DREAMCTL_BRIDGE_START_TIMEOUT_S": str(_START_S), "DREAMCTL_HOME": str(tmp)},
    )
    settings = GatewaySettings(
        robot_id=robot_id,
        zenoh_connect=[f"tcp/127.0.0.1:{port}"],
        ramp_in_s=_RAMP_IN_S,
        stats_window=round(duration_s * 60),
        home=tmp,
    )
    cpu: dict[str, float] = {}
    try:
        gw = _gateway_run(settings, policy, duration_s)
        cpu = {"sim": _cpu_pct(sim), "bridge": _cpu_pct(bridge)}
    finally:
        for proc in (bridge, sim):
            proc.terminate()
        _stop([bridge, sim], 30.0)
    robot, br = json.loads(sim_path.read_text()), json.loads(bridge_path.read_text())
    return {
        "latency_p50_ms": robot["latency_p50_ms"],
        "latency_p99_ms": robot["latency_p99_ms"],
        "rate_hz": robot["tagged_rate_hz"],
        "crc_errors": int(robot["crc_errors"] + br["state_crc_errors"]),
        "dropped": int(
            gw["states_missed"] + br["commands_missed"] + robot["commands_missed"] + br["tick_gaps"]
        ),
        "lowcmd_rate_hz": robot["lowcmd_rate_hz"],
        "gateway": gw,
        "robot": robot,
        "bridge": br,
        "cpu": cpu,
    }


def run_bridge_benchmark(
    duration_s: float = 60.0, physics_hz: float = 500.0, publish_hz: float = 500.0
) -> tuple[dict[str, Any], list[str]]:
    """Run both chains for ``duration_s`` each.

    Returns:
        The result (the JSON object the CLI prints last) and the human-readable report lines.

    Raises:
        InvalidInput: ``duration_s`` below :data:`MIN_DURATION_S`.
    """
    if duration_s < MIN_DURATION_S:
        raise InvalidInput("duration_s", f"must be >= {MIN_DURATION_S:g} s, got {duration_s:g}")
    load0 = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="dreamctl-bench-bridge-") as name:
        tmp = Path(name)
        meta = default_metadata(g1())
        policy = export_rsl_rl_actor(build_rsl_rl_actor(meta), meta, tmp, formats=("torchscript",))[
            "torchscript"
        ]
        bridge = _bridge_chain(tmp, policy, duration_s, physics_hz, publish_hz)
        zenoh = _zenoh_chain(tmp, policy, duration_s, physics_hz)
    load1 = os.getloadavg()[0]
    keys = ("latency_p50_ms", "latency_p99_ms", "rate_hz", "crc_errors", "dropped")
    result: dict[str, Any] = {
        k: round(float(bridge[k]), 4) if "ms" in k or "hz" in k else bridge[k] for k in keys
    }
    result.update(
        {f"zenoh_{k}": round(float(zenoh[k]), 4) if "ms" in k or "hz" in k else zenoh[k] for k in keys}
    )
    result["lowcmd_rate_hz"] = round(float(bridge["lowcmd_rate_hz"]), 3)
    result["bridge_cpu_pct"] = round(bridge["cpu"].get("bridge", 0.0), 1)
    result["load_avg"] = [round(load0, 2), round(load1, 2)]
    report = [
        f"bridge benchmark: {duration_s:g} s of policy control per chain, physics/state {physics_hz:g} Hz"
    ]
    for name, chain in (("bridge (gateway->zenoh->bridge->DDS->sim)", bridge), ("zenoh only", zenoh)):
        gw = chain["gateway"]
        report.append(
            f"  {name}: latency p50 {chain['latency_p50_ms']:.3f} p99 {chain['latency_p99_ms']:.3f} ms, "
            f"{chain['rate_hz']:.2f} Hz, crc errors {chain['crc_errors']}, dropped {chain['dropped']}, "
            f"gateway overruns {gw['overruns']}, final mode {gw['mode']}; CPU (% of a core) "
            + ", ".join(f"{k} {v:.0f}" for k, v in chain["cpu"].items())
        )
        if gw["mode"] != "running":
            report.append(f"  WARNING: the gateway left running: {gw['events']}")
    br = bridge["bridge"]
    report.append(
        f"  bridge: LowCmd_ at the robot {bridge['lowcmd_rate_hz']:.1f} Hz (publish {publish_hz:g} Hz), "
        f"deadline trips {br['deadline_trips']}, limit rejections {br['limit_rejections']}, "
        f"publish overruns {br['publish_overruns']}"
    )
    report.append(f"  machine: {os.cpu_count()} CPUs, load average {load0:.2f} -> {load1:.2f}")
    return result, report
