"""``dreamctl robot-bridge unitree``, ``dreamctl sim-robot --dds`` and ``dreamctl bench bridge``.

Registered from ``services.robot_gateway.cli``; imports lightly (DDS, Zenoh and MuJoCo load in
the command functions). The bridge opens its Zenoh session with the sim robot's options and
helper (``cli._robot_session``): toward the gateway it is the robot, with the same identity.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from pathlib import Path
from typing import Any

from services.cli.groups import subgroup

__all__ = ["add_sim_dds_arguments", "register", "run_dds_sim"]

logger = logging.getLogger(__name__)


def _dds_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dds-domain", type=int, help="DDS domain id (default 0, the robot's)")
    p.add_argument("--dds-interface", help="network interface for DDS, e.g. enp3s0 or lo")
    p.add_argument("--mode-machine", type=int, help="robot model, LowState_.mode_machine (default 5)")


def add_sim_dds_arguments(sim: argparse.ArgumentParser) -> None:
    """``--dds`` and its options on ``dreamctl sim-robot``."""
    sim.add_argument("--dds", action="store_true", help="speak Unitree SDK2 DDS (rt/lowcmd, rt/lowstate)")
    _dds_args(sim)
    sim.add_argument("--inspire-hands", action="store_true", help="with --dds: simulate Inspire hands")


def register(sub: argparse._SubParsersAction, robot_side_args: Any) -> None:
    """Add ``robot-bridge unitree`` and ``bench bridge``.

    Args:
        sub: The top-level sub-parsers.
        robot_side_args: ``cli``'s function adding the sim robot's Zenoh options to a parser.
    """
    p = sub.add_parser("robot-bridge", help="bridge the gateway's Zenoh protocol to a robot's own interface")
    bsub = p.add_subparsers(dest="bridge_command", metavar="ROBOT", required=True)
    uni = bsub.add_parser(
        "unitree", help="Unitree G1 over SDK2 DDS (rt/lowcmd, rt/lowstate; DREAMCTL_BRIDGE_* apply)"
    )
    robot_side_args(uni)
    _dds_args(uni)
    uni.add_argument("--free-waist", action="store_true", help="29-DoF mode: do not lock waist roll/pitch")
    uni.add_argument("--publish-hz", type=float, help="LowCmd_ rate, Hz (default 500)")
    uni.add_argument("--deadline-periods", type=float, help="gateway periods without command => damping")
    uni.add_argument("--hands", choices=["none", "inspire"], help="hands to drive (default none)")
    uni.add_argument("--no-state-crc", action="store_true", help="do not check LowState_ CRCs")
    uni.add_argument("--dry-run", action="store_true", help="log what would be sent; publish nothing on DDS")
    uni.add_argument("--latency-tag", action="store_true", help="state tick/command seq in LowCmd_.reserve")
    uni.add_argument("--duration", type=float, help="stop after this many seconds")
    uni.add_argument("--stats-out", type=Path, help="write the bridge's counters as JSON here at exit")
    uni.set_defaults(func=_bridge)

    bench = subgroup(sub, "bench", "run a service's benchmark against its reference").add_parser(
        "bridge", help="gateway -> bridge -> DDS sim robot vs gateway -> Zenoh sim robot"
    )
    bench.add_argument("--duration-s", type=float, default=60.0, help="seconds of policy control per chain")
    bench.add_argument("--physics-hz", type=float, default=500.0, help="sim physics and state rate")
    bench.add_argument("--publish-hz", type=float, default=500.0, help="the bridge's LowCmd_ rate")
    bench.add_argument("--out", type=Path, help="also write the result JSON here")
    bench.set_defaults(func=_bench)


def _bridge_settings(args: argparse.Namespace) -> Any:
    from pydantic import ValidationError

    from protos.errors import InvalidInput
    from services.robot_gateway.unitree_bridge import BridgeSettings

    overrides = {
        "robot_id": args.robot_id,
        "dds_domain": args.dds_domain,
        "dds_interface": args.dds_interface,
        "mode_machine": args.mode_machine,
        "publish_hz": args.publish_hz,
        "deadline_periods": args.deadline_periods,
        "hands": args.hands,
        "lock_waist": False if args.free_waist else None,
        "check_state_crc": False if args.no_state_crc else None,
        "dry_run": True if args.dry_run else None,
        "latency_tag": True if args.latency_tag else None,
    }
    try:
        return BridgeSettings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:  # name the setting, never a traceback
        first = exc.errors()[0]
        raise InvalidInput(".".join(str(p) for p in first["loc"]) or "settings", first["msg"]) from None


def _bridge(args: argparse.Namespace) -> int:
    from services.robot_gateway.cli import _robot_session
    from services.robot_gateway.unitree_bridge import UnitreeBridge, write_stats

    settings = _bridge_settings(args)
    session = _robot_session(args)
    bridge = UnitreeBridge(settings, session)
    try:
        bridge.start()
        done = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: done.set())
        done.wait(args.duration)
    finally:
        bridge.close()
        session.close()
        if args.stats_out:
            write_stats(args.stats_out, bridge.stats())
    logger.info("bridge done: %s", json.dumps(bridge.stats()))
    return 0


def run_dds_sim(args: argparse.Namespace) -> int:
    """``dreamctl sim-robot --dds``: the sim robot on DDS instead of Zenoh."""
    from services.robot_gateway.dds_sim import DdsSimConfig, DdsSimRobot
    from services.robot_gateway.sim_node import write_stats

    extra = {"dds_domain": args.dds_domain, "dds_interface": args.dds_interface}
    extra["mode_machine"] = args.mode_machine
    config = DdsSimConfig(
        task=args.task,
        physics_hz=args.physics_hz,
        state_hz=args.state_hz,
        harness=args.harness,
        hold_s=args.hold_s,
        hands=args.inspire_hands,
        **{k: v for k, v in extra.items() if v is not None},
    )
    robot = DdsSimRobot(config)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: robot.stop())
    try:
        stats = robot.run(args.duration)
    finally:
        robot.close()
    if args.stats_out:
        write_stats(args.stats_out, stats)
    logger.info("DDS sim robot done: %s", json.dumps(stats))
    return 0


def _bench(args: argparse.Namespace) -> int:
    from services.robot_gateway.bridge_bench import run_bridge_benchmark

    result, report = run_bridge_benchmark(args.duration_s, args.physics_hz, args.publish_hz)
    if args.out:
        args.out.write_text(json.dumps(result) + "\n")
    print("\n".join(report))
    print(json.dumps(result))
    return 0
