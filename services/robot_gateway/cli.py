"""``dreamctl gateway run|replay|estop|reset``, ``dreamctl sim-robot`` and ``dreamctl serve gateway``.

Every Zenoh session is authenticated and ACL'd by default (credentials under
``<DREAMCTL_HOME>/zenoh``, made on first start: ``services.common.zenoh_auth``); ``--insecure``
is the only way to run without, and says so at WARNING at every start.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

from protos.errors import InvalidInput
from services.cli.groups import subgroup
from services.common.g1_scene import PHYSICS_HZ
from services.robot_gateway import bridge_cli

__all__ = ["register"]

logger = logging.getLogger(__name__)


def _zenoh_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot-id", help="robot id (keys dreamctl/robot/ID/*); default g1")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT", help="zenoh endpoint")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help="zenoh endpoint")
    p.add_argument("--zenoh-config", type=Path, help="zenoh JSON5 config file to start from (TLS, ...)")
    p.add_argument(
        "--zenoh-credentials",
        type=Path,
        metavar="DIR",
        help="zenoh credentials directory (default <DREAMCTL_HOME>/zenoh, created on first start)",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="no zenoh authentication or ACL: anyone on the network can command the robot (logged)",
    )


def _robot_side_args(p: argparse.ArgumentParser) -> None:
    """Zenoh options of whatever is the robot toward the gateway (sim robot, robot bridge)."""
    _zenoh_args(p)


def _robot_session(args: argparse.Namespace) -> Any:
    """The Zenoh session of the robot side, shared by sim robot and bridge.

    Identity ``robot`` with the credentials of ``--zenoh-credentials`` (default
    ``<DREAMCTL_HOME>/zenoh``, created on first start), enforcing ``zenoh_io.robot_acl`` on its
    listener; ``--insecure``: neither (logged at WARNING).
    """
    from services.common.settings import load_settings
    from services.common.zenoh_auth import ensure_credentials, zenoh_credentials_dir
    from services.robot_gateway.zenoh_io import link_config, open_session

    credentials = None
    if not args.insecure:
        root = args.zenoh_credentials or zenoh_credentials_dir(load_settings().home)
        credentials = ensure_credentials(root)
    zconf = link_config(
        "robot",
        credentials,
        listen=args.listen or (),
        connect=args.connect or (),
        base_file=args.zenoh_config,
    )
    return open_session(zconf)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``gateway`` group and the ``sim-robot`` command."""
    p = sub.add_parser("gateway", help="robot gateway: 50 Hz policy loop over Zenoh, with safety")
    gsub = p.add_subparsers(dest="gateway_command", metavar="SUBCOMMAND", required=True)

    run = gsub.add_parser("run", help="run the control loop and its HTTP API (DREAMCTL_GATEWAY_* apply)")
    _zenoh_args(run)
    run.add_argument("--policy", type=Path, help="policy metadata JSON or artifact directory to load")
    run.add_argument("--start", action="store_true", help="start the policy once state arrives")
    run.add_argument(
        "--target",
        type=float,
        nargs=3,
        metavar=("X", "Y", "Z"),
        help="with --start: the task command's target_pos (start frame, m) for an autonomous policy",
    )
    run.add_argument("--record", type=Path, help="record states and commands to this .dcrec file")
    run.add_argument("--host", help="HTTP bind address")
    run.add_argument("--port", type=int, help="HTTP port")
    run.set_defaults(func=_run)

    rep = gsub.add_parser("replay", help="play a .dcrec recording or a RobotTrajectory .npz open-loop")
    rep.add_argument("input", type=Path, help="recording (.dcrec) or RobotTrajectory (.npz)")
    _zenoh_args(rep)
    rep.add_argument("--wait-state-s", type=float, default=10.0, help="how long to wait for robot state")
    rep.set_defaults(func=_replay)

    est = gsub.add_parser("estop", help="send an e-stop on dreamctl/robot/ID/estop as the operator")
    _zenoh_args(est)
    est.set_defaults(func=_estop)

    rst = gsub.add_parser(
        "reset", help="clear the e-stop latch (gateway and robot) as the operator: dreamctl/robot/ID/reset"
    )
    _zenoh_args(rst)
    rst.set_defaults(func=_reset)

    sim = sub.add_parser("sim-robot", help="MuJoCo G1 speaking the robot protocol over Zenoh (or DDS)")
    sim.add_argument("--task", default="none", help="task scene (none, punch, ...)")
    sim.add_argument(
        "--physics-hz",
        type=float,
        default=PHYSICS_HZ,
        help=f"physics/PD rate, Hz (default {PHYSICS_HZ:g}: the trainer's)",
    )
    sim.add_argument(
        "--state-hz",
        type=float,
        default=PHYSICS_HZ,
        help=f"state rate, Hz (divides physics-hz; default {PHYSICS_HZ:g})",
    )
    sim.add_argument("--harness", action="store_true", help="fix the pelvis in the world (gantry)")
    sim.add_argument(
        "--hold-s",
        type=float,
        default=None,
        help="hold the pelvis until this long after the first command, then release it (gantry let go)",
    )
    sim.add_argument("--video", type=Path, help="render the commanded part of the run into this .gif")
    sim.add_argument("--video-fps", type=float, default=25.0, help="frame rate of the .gif (default 25)")
    sim.add_argument("--duration", type=float, help="stop after this many seconds")
    sim.add_argument("--stats-out", type=Path, help="write latency/loop statistics JSON here at exit")
    _robot_side_args(sim)
    sim.add_argument("--realtime-priority", type=int, help="SCHED_FIFO priority (needs root)")
    bridge_cli.add_sim_dds_arguments(sim)
    sim.set_defaults(func=_sim_robot)
    bridge_cli.register(sub, _robot_side_args)

    serve = subgroup(sub, "serve", "run a service's HTTP API").add_parser(
        "gateway", help="the robot gateway (settings from DREAMCTL_GATEWAY_*)"
    )
    serve.add_argument("--host", help="bind address (default DREAMCTL_GATEWAY_HOST or 127.0.0.1)")
    serve.add_argument("--port", type=int, help="port (default DREAMCTL_GATEWAY_PORT or 8040)")
    serve.set_defaults(func=_serve_cmd)

    bench = subgroup(sub, "bench", "run a service's benchmark against its reference").add_parser(
        "gateway", help="sim robot + gateway on loopback vs a bare Zenoh ping-pong"
    )
    bench.add_argument("--duration", type=float, default=60.0, help="seconds of policy control (>= 60)")
    bench.add_argument("--physics-hz", type=float, default=500.0, help="sim physics and state rate")
    bench.add_argument("--out", type=Path, help="also write the result JSON here")
    bench.add_argument("--realtime-priority", type=int, help="SCHED_FIFO for sim robot and gateway")
    bench.set_defaults(func=_bench)


def _settings(args: argparse.Namespace, **extra: Any) -> Any:
    from services.robot_gateway.config import GatewaySettings

    overrides = {
        "robot_id": args.robot_id,
        "zenoh_connect": args.connect,
        "zenoh_listen": args.listen,
        "zenoh_config": args.zenoh_config,
        "zenoh_credentials": args.zenoh_credentials,
        "zenoh_insecure": True if args.insecure else None,
        **extra,
    }
    return GatewaySettings(**{k: v for k, v in overrides.items() if v is not None})


def _serve(settings: Any, start: bool = False, command: Any = None) -> int:
    import uvicorn

    from services.robot_gateway.app import create_gateway_app

    logging.getLogger().setLevel(settings.log_level)  # the CLI entry point installed the handler
    app = create_gateway_app(settings)
    if start:  # the lifespan creates the gateway once uvicorn runs; start it when state is fresh
        threading.Thread(target=_start_when_ready, args=(app, command), daemon=True).start()

    uvicorn.run(app, host=settings.host, port=settings.port, log_config=None)
    return 0


def _start_when_ready(app: Any, command: Any = None, timeout_s: float = 30.0) -> None:
    from services.robot_gateway.gateway import GatewayConflict

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        gateway = getattr(app.state, "gateway", None)
        if gateway is not None:
            try:
                gateway.start(command)
                return
            except GatewayConflict:
                pass
            except InvalidInput as exc:  # a command that does not fit the policy: never retried
                logger.error("--start refused: %s", exc)
                return
        time.sleep(0.2)
    logger.error("--start: no fresh state within %.0f s", timeout_s)


def _run(args: argparse.Namespace) -> int:
    from protos.task_command import TaskCommand

    if args.target is not None and not args.start:
        raise InvalidInput("--target", "is the task command of --start; give --start too")
    extra = {"policy": args.policy, "record": args.record, "host": args.host, "port": args.port}
    try:
        command = TaskCommand(target_pos=args.target) if args.target is not None else None
    except ValueError as exc:
        raise InvalidInput("--target", str(exc)) from None
    return _serve(_settings(args, **extra), start=args.start, command=command)


def _serve_cmd(args: argparse.Namespace) -> int:
    """``dreamctl serve gateway [--host H] [--port P]``: the gateway with settings from the env."""
    from services.common.settings import load_settings
    from services.robot_gateway.config import GatewaySettings

    settings = load_settings(GatewaySettings)
    overrides = {k: v for k, v in {"host": args.host, "port": args.port}.items() if v is not None}
    return _serve(settings.model_copy(update=overrides))


def _bench(args: argparse.Namespace) -> int:
    from services.robot_gateway.bench import run_benchmark

    result, report = run_benchmark(args.duration, args.physics_hz, args.realtime_priority)
    if args.out:
        args.out.write_text(json.dumps(result) + "\n")
    print("\n".join(report))
    print(json.dumps(result))
    return 0


def _replay(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from protos.embodiment import g1
    from protos.trajectory import RobotTrajectory
    from services.robot_gateway.gateway import ACTIVE_MODES, GatewayConflict
    from services.robot_gateway.service import open_gateway
    from services.robot_gateway.sources import CommandSource, RecordingSource, TrajectorySource

    settings = _settings(args)
    source: CommandSource
    if args.input.suffix == ".npz":
        source = TrajectorySource(RobotTrajectory.load(args.input), settings.control_hz, g1())
    else:
        source = RecordingSource(args.input)
    with open_gateway(settings) as gateway:
        gateway.set_source(source)
        deadline = time.monotonic() + args.wait_state_s
        while True:
            try:
                gateway.start()
                break
            except GatewayConflict as exc:
                if time.monotonic() > deadline:
                    raise InvalidInput("robot", f"cannot start: {exc}") from None
                time.sleep(0.1)
        with tqdm(desc=f"replaying {source.name}", unit="tick") as bar:
            last = 0
            while gateway.mode in ACTIVE_MODES:
                time.sleep(0.1)
                ticks = gateway.scheduler.stats.ticks
                bar.update(ticks - last)
                last = ticks
        print(json.dumps(gateway.status().model_dump(include={"mode", "commands_sent", "overruns"})))
    return 0


def _operator_put(args: argparse.Namespace, what: str) -> int:
    from protos.robot import RobotKeys
    from services.robot_gateway.service import session_from_settings
    from services.robot_gateway.zenoh_io import publish_estop, publish_reset

    settings = _settings(args)
    session = session_from_settings(settings, identity="operator")
    try:
        time.sleep(0.5)  # let the peers' subscriptions arrive before the (reliable) put
        if not list(session.info.peers_zid()):
            raise InvalidInput("--connect", "no peer reached: wrong endpoint or credentials")
        publish = publish_estop if what == "e-stop" else publish_reset
        publish(session, RobotKeys(settings.robot_id), "cli")
    finally:
        session.close()
    print(f"{what} sent to {settings.robot_id}")
    return 0


def _estop(args: argparse.Namespace) -> int:
    return _operator_put(args, "e-stop")


def _reset(args: argparse.Namespace) -> int:
    return _operator_put(args, "reset")


def _sim_robot(args: argparse.Namespace) -> int:
    if args.dds:
        return bridge_cli.run_dds_sim(args)
    if args.video is not None and "DISPLAY" not in os.environ:
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; read at import
    from services.robot_gateway.sim_node import SimNodeConfig, SimRobotNode, write_stats

    config = SimNodeConfig(
        robot_id=args.robot_id or "g1",
        task=args.task,
        physics_hz=args.physics_hz,
        state_hz=args.state_hz,
        harness=args.harness,
        video=args.video,
        video_fps=args.video_fps,
        hold_s=args.hold_s,
    )
    from services.robot_gateway.scheduler import set_realtime

    set_realtime(args.realtime_priority)  # before the session: Zenoh's threads inherit it
    session = _robot_session(args)
    node = SimRobotNode(config, session)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: node.stop())
    try:
        stats = node.run(args.duration)
    finally:
        node.close()
        session.close()
    if args.stats_out:
        write_stats(args.stats_out, stats)
    logger.info("sim robot done: %s", json.dumps(stats))
    return 0
