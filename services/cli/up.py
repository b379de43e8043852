"""``dreamctl up``: every service of the system on one machine, supervised (``services.cli.supervisor``).

Processes (each a ``dreamctl`` subcommand, so the same commands compose.yaml runs):

======================  =============================================  =========================
name                    command                                        when
======================  =============================================  =========================
retarget-api            ``serve retarget``                             always
retarget-worker-<i>     ``retarget worker``                            ``--retarget-workers``
prior-api               ``serve prior [--checkpoint C]``               always; ``--checkpoint``
                                                                       when C exists
prior-worker-<i>        ``prior worker``                               ``--prior-workers``
prior-train-worker-<i>  ``prior train-worker``                         ``--prior-train-workers``
trainer-api             ``serve trainer``                              always
trainer-worker-<i>      ``trainer worker``                             ``--trainer-workers``
gateway                 ``gateway run --listen tcp/127.0.0.1:Z``       always
sim-robot               ``sim-robot --connect tcp/127.0.0.1:Z``        unless ``--no-sim``
======================  =============================================  =========================

C is ``--prior-checkpoint`` or ``<home>/checkpoints/demo-prior``. Without one the prior server
starts with no default model: ``POST /v1/trainings`` trains one (on the train worker), and every
finished checkpoint in ``<home>/checkpoints`` is served by id without a restart.

All share ``DREAMCTL_HOME``, hence one embedded Redis (started here first) and one artifact store;
the gateway and the simulated robot meet over Zenoh on loopback (multicast scouting off) on port
Z = ``--zenoh-port``, else ``--base-port`` + :data:`ZENOH_OFFSET`, else :data:`ZENOH_PORT`, with
user/password authentication and the ACLs on: ``up`` creates the credentials under
``<home>/zenoh`` before it starts anything (``services.common.zenoh_auth``), the gateway
listens as ``gateway``, the sim robot connects as ``robot``, and ``dreamctl gateway estop|reset
--connect tcp/127.0.0.1:Z`` act as ``operator``. ``--insecure`` turns all of that off (logged).
A service whose command this build does not have is listed as skipped, with the reason.

Without ``REDIS_URL`` the embedded Redis is one of the supervised children (``redis``, started and
answering before the others, stopped after them): restarted when it dies, from its AOF, so no
queued job is lost; meanwhile the APIs answer 503 with ``Retry-After`` and workers wait for it.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from protos.errors import InvalidInput

if TYPE_CHECKING:
    from services.cli.supervisor import Supervisor

__all__ = ["PORTS", "ZENOH_OFFSET", "ZENOH_PORT", "plan", "ports_from", "register", "zenoh_port"]

PORTS = {"retarget-api": 8101, "prior-api": 8102, "trainer-api": 8104, "gateway": 8040}
"""Default HTTP ports (``--base-port`` shifts them all)."""

ZENOH_PORT = 7448
"""Default loopback Zenoh port between gateway and sim robot."""
ZENOH_OFFSET = 10
"""With ``--base-port B`` and no ``--zenoh-port``: Zenoh on B + 10 (the HTTP ports are B..B+3), so
two stacks with different base ports never share a Zenoh port."""


def zenoh_port(args: argparse.Namespace) -> int:
    """The Zenoh port of ``up``: ``--zenoh-port``, else base + :data:`ZENOH_OFFSET`, else 7448."""
    if args.zenoh_port is not None:
        return int(args.zenoh_port)
    return ZENOH_PORT if args.base_port is None else int(args.base_port) + ZENOH_OFFSET


def ports_from(base: int) -> dict[str, int]:
    """The services' ports under ``--base-port base``: consecutive, in :data:`PORTS` order."""
    return {k: base + i for i, k in enumerate(PORTS)}


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``dreamctl up``."""
    p = sub.add_parser("up", help="start every service on this machine, supervised (Ctrl-C stops all)")
    p.add_argument("--home", type=Path, help="DREAMCTL_HOME for every service (default: the setting)")
    p.add_argument("--host", default="127.0.0.1", help="bind address of the HTTP APIs")
    p.add_argument("--base-port", type=int, help="ports from here on (default 8101/8102/8104/8040)")
    p.add_argument("--retarget-workers", type=int, default=2, help="retarget worker processes (default 2)")
    p.add_argument("--prior-workers", type=int, default=1, help="prior worker processes (default 1)")
    p.add_argument(
        "--prior-train-workers", type=int, default=1, help="prior train worker processes (default 1)"
    )
    p.add_argument("--trainer-workers", type=int, default=1, help="trainer worker processes (default 1)")
    p.add_argument(
        "--prior-checkpoint", help="default prior model (default <home>/checkpoints/demo-prior if it exists)"
    )
    p.add_argument("--zenoh-port", type=int, help="loopback Zenoh port (default --base-port + 10, or 7448)")
    p.add_argument(
        "--insecure",
        action="store_true",
        help="robot link without zenoh authentication or ACL: anyone on loopback can command the robot",
    )
    p.add_argument("--no-sim", action="store_true", help="do not start the MuJoCo sim robot")
    p.add_argument("--sim-task", default="none", help="scene of the sim robot (default none)")
    p.add_argument("--dry-run", action="store_true", help="print the plan and exit")
    p.set_defaults(func=_up)


def _counts(args: argparse.Namespace) -> None:
    for name in ("retarget_workers", "prior_workers", "prior_train_workers", "trainer_workers"):
        v = getattr(args, name)
        if not 0 <= v <= 32:
            raise InvalidInput(f"--{name.replace('_', '-')}", f"must be in 0..32, got {v}")
    if args.base_port is not None and not 1024 <= args.base_port <= 65000:
        raise InvalidInput("--base-port", f"must be in 1024..65000, got {args.base_port}")
    if args.zenoh_port is not None and not 1024 <= args.zenoh_port <= 65535:
        raise InvalidInput("--zenoh-port", f"must be in 1024..65535, got {args.zenoh_port}")


def _has_command(parser: argparse.ArgumentParser, path: tuple[str, ...]) -> bool:
    node: argparse.ArgumentParser | None = parser
    for word in path:
        subs = [a for a in node._actions if isinstance(a, argparse._SubParsersAction)] if node else []
        node = next((s.choices[word] for s in subs if word in s.choices), None)
        if node is None:
            return False
    return True


def plan(args: argparse.Namespace, home: Path) -> tuple[list, list[tuple[str, str]]]:
    """The processes to run and the skipped ones with reasons: ``(specs, [(name, reason)])``."""
    from services.cli import build_parser
    from services.cli.supervisor import ServiceSpec

    _counts(args)
    parser = build_parser()
    ports = dict(PORTS) if args.base_port is None else ports_from(args.base_port)
    host = args.host
    url_host = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    specs: list[ServiceSpec] = []
    skipped: list[tuple[str, str]] = []

    def api(name: str, command: tuple[str, ...], extra: tuple[str, ...] = ()) -> bool:
        if not _has_command(parser, command):
            skipped.append((name, f"this build has no `dreamctl {' '.join(command)}`"))
            return False
        port = ports[name]
        argv = (*command, "--host", host, "--port", str(port), *extra)
        specs.append(ServiceSpec(name, argv, url=f"http://{url_host}:{port}"))
        return True

    def workers(prefix: str, command: tuple[str, ...], count: int) -> None:
        if count and not _has_command(parser, command):
            skipped.append((prefix, f"this build has no `dreamctl {' '.join(command)}`"))
            return
        specs.extend(ServiceSpec(f"{prefix}-{i + 1}", command) for i in range(count))

    if api("retarget-api", ("serve", "retarget")):
        workers("retarget-worker", ("retarget", "worker"), args.retarget_workers)

    checkpoint = args.prior_checkpoint or str(home / "checkpoints" / "demo-prior")
    given = args.prior_checkpoint is not None or Path(checkpoint).exists()
    if api("prior-api", ("serve", "prior"), ("--checkpoint", checkpoint) if given else ()):
        workers("prior-worker", ("prior", "worker"), args.prior_workers)
        workers("prior-train-worker", ("prior", "train-worker"), args.prior_train_workers)

    n_trainer = len(specs)
    if api("trainer-api", ("serve", "trainer")):
        workers("trainer-worker", ("trainer", "worker"), args.trainer_workers)
    prior_url = {"DREAMCTL_TRAINER_PRIOR_URL": f"http://{url_host}:{ports['prior-api']}"}
    specs[n_trainer:] = [replace(s, env={**s.env, **prior_url}) for s in specs[n_trainer:]]

    zenoh = f"tcp/127.0.0.1:{zenoh_port(args)}"
    gw_port = ports["gateway"]
    insecure = ("--insecure",) if args.insecure else ()
    specs.append(
        ServiceSpec(
            "gateway",
            ("gateway", "run", "--listen", zenoh, "--host", host, "--port", str(gw_port), *insecure),
            url=f"http://{url_host}:{gw_port}",
        )
    )
    if not args.no_sim:
        sim = ("sim-robot", "--connect", zenoh, "--task", args.sim_task, *insecure)
        specs.append(ServiceSpec("sim-robot", sim))
    return specs, skipped


def _up(args: argparse.Namespace) -> int:
    from services.cli.supervisor import Supervisor
    from services.common.settings import CommonSettings, load_settings

    settings = load_settings()
    if args.home is not None:
        settings = CommonSettings(home=args.home)
    home = settings.home
    env = {**os.environ, "DREAMCTL_HOME": str(home)}
    specs, skipped = plan(args, home)
    for name, reason in skipped:
        print(f"skipped   {name}: {reason}", flush=True)
    if args.insecure:
        print("WARNING   zenoh: --insecure: no authentication, no ACL on the robot link", flush=True)
    elif not args.dry_run:  # before any process starts: they all read the same files
        from services.common.zenoh_auth import ensure_credentials, zenoh_credentials_dir

        credentials = ensure_credentials(zenoh_credentials_dir(home))
        print(f"zenoh     auth + ACL on, credentials in {credentials.root}", flush=True)
    if args.dry_run:
        for s in specs:
            print(f"{s.name:18s} dreamctl {' '.join(s.argv)}" + (f"   {s.url}" if s.url else ""))
        return 0
    log_dir = home / "logs" / "up"
    redis_sup = None if settings.redis_url else _supervise_redis(home, log_dir, env)
    sup = Supervisor(specs, log_dir, env=env)
    stopping = threading.Event()

    def _stop(signum: int, frame: FrameType | None) -> None:
        stopping.set()
        sup.request_stop()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    sup.start()
    late = sup.wait_healthy(also_poll=() if redis_sup is None else (redis_sup,))
    for s in specs:
        state = "NOT HEALTHY" if s.name in late else "up"
        print(f"{s.name:18s} {state:11s} {s.url or ''}", flush=True)
    print(f"logs in {log_dir}; Ctrl-C stops everything", flush=True)
    while not stopping.wait(sup.options.poll_s):
        if redis_sup is not None:
            redis_sup.poll()
        sup.poll()
    print("stopping…", file=sys.stderr, flush=True)
    codes = sup.stop()  # workers give their jobs back to Redis first, so it stops last
    if redis_sup is not None:
        from services.common.redis_server import clear_supervised

        codes |= redis_sup.stop()  # SIGTERM: it saves; its AOF keeps every queued job for next time
        clear_supervised(home)
    print(f"stopped {len(codes)} processes", flush=True)
    return 0


def _supervise_redis(home: Path, log_dir: Path, env: dict[str, str]) -> Supervisor | None:
    """Run the embedded Redis of ``home`` as a supervised child (restarted when it dies).

    A server already running as a daemon (started by an earlier command) is stopped first (it
    saves) and taken over; one that another ``dreamctl up`` supervises is left to it (None).
    """
    from services.cli.supervisor import ServiceSpec, Supervisor
    from services.common.redis_server import (
        START_TIMEOUT_S,
        answers,
        embedded_url,
        server_command,
        stop_embedded,
        supervised,
    )

    if supervised(home):
        print(f"redis     {embedded_url(home)} (supervised by another dreamctl up)", flush=True)
        return None
    if stop_embedded(home):
        print("redis     stopped the running embedded server to supervise it", flush=True)
    command = tuple(server_command(home, os.getpid()))
    sup = Supervisor([ServiceSpec("redis", ("redis-server",), command=command)], log_dir, env=env)
    sup.start()
    deadline = time.monotonic() + START_TIMEOUT_S
    while not answers(home):
        if time.monotonic() > deadline:
            sup.stop()
            raise RuntimeError(f"embedded redis did not answer within {START_TIMEOUT_S} s; see {log_dir}")
        sup.poll()
        time.sleep(0.05)
    print(f"redis     {embedded_url(home)} (supervised: restarted when it dies)", flush=True)
    return sup
