"""``dreamctl demo``: start the stack if it is not running, run (or resume) the demo, write the report."""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from protos.errors import InvalidInput

__all__ = ["register"]

_APIS = ("retarget", "prior", "trainer")
"""The APIs the demo talks to (``dreamctl up`` names them ``<name>-api``)."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``dreamctl demo``."""
    p = sub.add_parser(
        "demo",
        help="the whole pipeline on the demo data through the services' HTTP APIs; writes a report",
        description=(
            "dataset → prior → Punch batch → PPO policy → sim robot via the gateway → report.html. "
            "Starts `dreamctl up` when the services are not reachable; rerun to resume."
        ),
    )
    p.add_argument(
        "--run-id", default="demo", help="run id: runs/demo-<id>/ (same id = resume; default demo)"
    )
    p.add_argument(
        "--preset", default="default", help="default (≈30 min on 2 cores) or smoke (a minute or two)"
    )
    p.add_argument("--home", type=Path, help="DREAMCTL_HOME (default: the setting)")
    p.add_argument("--base-port", type=int, help="ports of the stack (as `dreamctl up --base-port`)")
    p.add_argument("--retarget-url", help="retarget API (default http://127.0.0.1:8101)")
    p.add_argument("--prior-url", help="prior API (default http://127.0.0.1:8102)")
    p.add_argument("--trainer-url", help="trainer API (default http://127.0.0.1:8104)")
    p.add_argument("--no-start", action="store_true", help="never start the stack; fail if it is not up")
    p.add_argument("--keep-up", action="store_true", help="leave a stack this command started running")
    p.add_argument("--stage", action="append", help="run only these stages (repeatable; default all)")
    p.set_defaults(func=_demo)

    from services.cli.groups import subgroup

    bench = subgroup(sub, "bench", "benchmarks: ours against a named reference, side by side")
    b = bench.add_parser(
        "skill-robot",
        help="an autonomous policy on the sim robot through the gateway, N runs from task commands",
        description=(
            "Each run: a fresh gateway + MuJoCo sim robot on a private Zenoh port, the policy loaded, "
            "POST /v1/control/start with a target drawn from the task's range (the appendix's, not "
            "the training batch's); the punch and the posture are judged from the robot's own state "
            "stream. Prints one JSON line per run and a summary line."
        ),
    )
    b.add_argument("--policy", type=Path, required=True, help="policy artifact directory")
    b.add_argument("--runs", type=int, default=10, help="runs (default 10)")
    b.add_argument("--seed", type=int, default=0, help="seed of the target draws")
    b.add_argument("--after-s", type=float, default=5.0, help="watch this long after the clip, s")
    b.add_argument("--logs", type=Path, default=Path("runs/skill-robot"), help="log directory")
    b.add_argument("--out", type=Path, help="also write the results JSON here")
    b.set_defaults(func=_bench_skill_robot)


def _urls(args: argparse.Namespace) -> dict[str, str]:
    from services.cli.up import PORTS, ports_from

    ports = PORTS if args.base_port is None else ports_from(args.base_port)
    given = {"retarget": args.retarget_url, "prior": args.prior_url, "trainer": args.trainer_url}
    return {k: (given[k] or f"http://127.0.0.1:{ports[f'{k}-api']}").rstrip("/") for k in _APIS}


def _healthy(urls: dict[str, str]) -> list[str]:
    """The services that do not answer ``/healthz`` with 200."""
    import httpx  # the CLI's registration stays light (dreamctl on a machine with torch only)

    down = []
    for name, url in urls.items():
        try:
            if httpx.get(f"{url}/healthz", timeout=3.0).status_code != 200:
                down.append(name)
        except httpx.HTTPError:
            down.append(name)
    return down


def _start_stack(args: argparse.Namespace, home: Path, log: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "services.cli", "up", "--home", str(home), "--no-sim"]
    if args.base_port is not None:
        cmd += ["--base-port", str(args.base_port)]
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("ab") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def _stop_stack(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)  # dreamctl up stops every service it started
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def _demo(args: argparse.Namespace) -> int:
    from services.common.settings import CommonSettings
    from services.demo.config import PRESETS
    from services.demo.run import STAGES, DemoError, DemoRun, Endpoints

    logging.getLogger("httpx").setLevel(logging.WARNING)  # one progress line per change, not per poll
    if args.preset not in PRESETS:
        raise InvalidInput("--preset", f"unknown preset {args.preset!r} (known: {', '.join(PRESETS)})")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}", args.run_id):
        raise InvalidInput("--run-id", f"{args.run_id!r}: letters, digits, '.', '_', '-' (≤ 64)")
    stages = tuple(args.stage or STAGES)
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise InvalidInput("--stage", f"unknown stage(s) {unknown} (known: {', '.join(STAGES)})")
    settings = CommonSettings() if args.home is None else CommonSettings(home=args.home)
    home = Path(settings.home).expanduser()
    token = settings.api_token.get_secret_value() if settings.api_token is not None else None
    urls = _urls(args)
    run_dir = home / "runs" / f"demo-{args.run_id}"
    stack = None
    down = _healthy(urls)
    if down:
        if args.no_start:
            raise InvalidInput("--no-start", f"not reachable: {', '.join(f'{d} ({urls[d]})' for d in down)}")
        log = run_dir / "stack.log"
        print(f"[demo] starting `dreamctl up` (log: {log})", flush=True)
        stack = _start_stack(args, home, log)
        deadline = time.monotonic() + 300.0
        while (down := _healthy(urls)) and time.monotonic() < deadline:
            if stack.poll() is not None:
                print(f"[demo] `dreamctl up` exited with {stack.returncode}; see {log}", file=sys.stderr)
                return 1
            time.sleep(1.0)
        if down:
            _stop_stack(stack)
            print(f"[demo] not healthy after 300 s: {', '.join(down)}; see {log}", file=sys.stderr)
            return 1
    try:
        endpoints = Endpoints(urls["retarget"], urls["prior"], urls["trainer"], token)
        run = DemoRun(PRESETS[args.preset], home, args.run_id, endpoints, say=lambda s: print(s, flush=True))
        report = run.run(stages)
    except DemoError as exc:
        print(f"[demo] failed: {exc} (rerun the same command to resume)", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("[demo] interrupted: rerun the same command to resume", file=sys.stderr)
        return 130
    finally:
        if stack is not None and not args.keep_up:
            print("[demo] stopping the stack it started", flush=True)
            _stop_stack(stack)
    print(f"[demo] report: {report}")
    return 0


def _bench_skill_robot(args: argparse.Namespace) -> int:
    import json

    from services.demo.robot_runs import RobotRunError, draw_targets, run_on_sim_robot

    if args.runs <= 0:
        raise InvalidInput("runs", f"must be > 0, got {args.runs}")
    if not args.after_s >= 0:
        raise InvalidInput("after_s", f"must be >= 0, got {args.after_s}")
    if not args.policy.is_dir():
        raise InvalidInput("policy", f"{args.policy} is not a policy directory")
    results: list[dict[str, object]] = []
    for k, target in enumerate(draw_targets(args.runs, seed=args.seed)):
        xyz = [float(x) for x in target]
        try:
            record = run_on_sim_robot(
                args.policy, xyz, args.logs / f"run-{k}", after_s=args.after_s
            ).to_json()
        except RobotRunError as exc:  # e.g. a target outside the trained range: refused, counted
            record = {"target": xyz, "refused": str(exc), "outcome": {}, "status": {}}
        results.append(record)
        print(json.dumps({"run": k} | record), flush=True)
    outs: list[dict] = [r["outcome"] for r in results if r["outcome"]]  # type: ignore[misc]
    errors = [o["min_wrist_error_m"] for o in outs if o["min_wrist_error_m"] is not None]
    statuses: list[dict] = [r["status"] for r in results]  # type: ignore[misc]
    hz = [st["loop_hz"] for st in statuses if st.get("loop_hz")]
    summary = {
        "runs": len(results),
        "refused": len(results) - len(outs),
        "upright": sum(bool(o["upright"]) for o in outs),
        "success": sum(bool(o["success"]) for o in outs),
        "success_strict": sum(bool(o["success_strict"]) for o in outs),
        "median_wrist_error_m": sorted(errors)[len(errors) // 2] if errors else None,
        "loop_hz_mean": sum(hz) / len(hz) if hz else None,
    }
    print(json.dumps({"summary": summary}), flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps({"summary": summary, "runs": results}, indent=2) + "\n")
    return 0
