"""``dreamctl retarget …`` (run, worker, preview) and ``dreamctl serve retarget``.

Imports lightly: JAX, torch and the retargeter load inside the commands only.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from protos.errors import InvalidInput
from services.cli.groups import add_serve_arguments, run_app, subgroup
from services.retarget.bench import register_bench

__all__ = ["RUN_MIN_SECONDS", "register"]

RUN_MIN_SECONDS = 0.5
"""``retarget run`` fails clips shorter than this (s): a clip of under half a second carries no
motion worth a trajectory, and is usually a truncated file."""

SERVE_PORT = 8101
"""Default port of ``dreamctl serve retarget``."""


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``retarget`` command group and ``serve retarget``."""
    p = sub.add_parser("retarget", help="human motion -> G1 trajectories and robot-space datasets")
    rsub = p.add_subparsers(dest="retarget_command", metavar="SUBCOMMAND", required=True)

    run = rsub.add_parser("run", help="retarget (or convert) files locally: one RobotTrajectory per clip")
    run.add_argument(
        "--format", required=True, help="ingest format (intermimic, mocap53, g1, amass, bvh, ...)"
    )
    run.add_argument("--input", required=True, help="file, directory or glob (quote it)")
    run.add_argument("--out", type=Path, required=True, help="output directory (<clip>.npz + report.json)")
    run.add_argument(
        "--fps", type=float, default=None, help="frame rate of the input files, where they lack it"
    )
    run.add_argument("--output-fps", type=float, default=None, help="resample outputs to this rate")
    run.add_argument("--subject-height", type=float, default=None, help="subject height, m")
    run.add_argument("--text-keywords", nargs="+", default=(), help="keep only segments annotated with these")
    run.add_argument("--text-pad-s", type=float, default=0.0, help="seconds around each retrieved segment")
    run.add_argument("--no-text-sidecar", action="store_true", help="ignore <stem>.json/.txt sidecar texts")
    run.add_argument("--min-seconds", type=float, default=RUN_MIN_SECONDS, help="fail shorter clips")
    run.add_argument(
        "--retarget-config", default=None, help="RetargetConfig overrides as JSON, e.g. '{\"buckets\": [64]}'"
    )
    run.set_defaults(func=_run)

    worker = rsub.add_parser("worker", help="process dataset jobs from the retarget stream until stopped")
    worker.add_argument(
        "--concurrency", type=int, default=None, help="jobs at once (threads sharing one retargeter)"
    )
    worker.set_defaults(func=_worker)

    prev = rsub.add_parser("preview", help="animated GIF: source skeleton beside the G1 keypoint skeleton")
    prev.add_argument("file", type=Path, help="RobotTrajectory .npz")
    prev.add_argument(
        "--source", type=Path, default=None, help="the human clip file (default: from the file's meta)"
    )
    prev.add_argument(
        "--source-format", default=None, help="format of --source (default: from the file's meta)"
    )
    prev.add_argument("--out", type=Path, required=True, help="output .gif")
    prev.add_argument("--fps", type=float, default=20.0, help="GIF frame rate (default 20)")
    prev.add_argument("--size", type=int, default=320, help="panel size, px (default 320)")
    prev.add_argument("--max-frames", type=int, default=400, help="longest GIF, frames (default 400)")
    prev.set_defaults(func=_preview)

    register_bench(sub)

    serve = subgroup(sub, "serve", "run a service's HTTP API")
    sp = serve.add_parser("retarget", help="the retarget API (dataset builds)")
    add_serve_arguments(sp, default_port=SERVE_PORT)
    sp.set_defaults(func=_serve)


def _safe_name(name: str, taken: set[str]) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._") or "clip"
    out, k = base, 1
    while out in taken:
        out, k = f"{base}-{k}", k + 1
    taken.add(out)
    return out


def _service_logging(level: str, service: str) -> None:
    """One log handler for a long-running service: drop the CLI's basicConfig one, then ``setup_logging``."""
    from services.common.logging import setup_logging

    root = logging.getLogger()
    for handler in [h for h in root.handlers if h.get_name() != "dreamctl"]:
        root.removeHandler(handler)
    setup_logging(level, service)
    _quiet_jax()


def _quiet_jax() -> None:
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)  # "no TPU" notices


def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from services.common.artifacts import atomic_write_json
    from services.common.settings import load_settings
    from services.retarget.formats import FormatOptions, expand_paths
    from services.retarget.items import (
        ItemSpec,
        RetargeterPool,
        convert_file,
        parse_retarget_config,
        retarget_config_dict,
    )
    from services.retarget.jit_cache import enable_compilation_cache
    from services.retarget.service_config import RetargetServiceSettings

    settings = load_settings(RetargetServiceSettings)
    try:
        overrides = json.loads(args.retarget_config) if args.retarget_config else {}
    except json.JSONDecodeError as exc:
        raise InvalidInput("--retarget-config", f"not JSON ({exc})") from None
    config = parse_retarget_config(overrides, "--retarget-config")
    texts = {
        "keywords": list(args.text_keywords),
        "pad_s": args.text_pad_s,
        "sidecar": not args.no_text_sidecar,
    }
    raw = {"fps": args.fps, "subject_height": args.subject_height, "texts": texts}
    options = FormatOptions.parse({k: v for k, v in raw.items() if v is not None})
    files = expand_paths(args.format, args.input)
    _quiet_jax()
    enable_compilation_cache(settings.compilation_cache)
    pool = RetargeterPool()
    args.out.mkdir(parents=True, exist_ok=True)
    clips: list[dict[str, Any]] = []
    failures: list[dict[str, Any]] = []
    taken: set[str] = set()
    min_frames = max(1, round(args.min_seconds * 20.0))
    for path in tqdm(files, desc="retarget", unit="file"):
        spec = ItemSpec(f"{args.format}:{path.name}", args.format, path.resolve(), options)
        try:
            results = convert_file(spec, lambda: pool.get(config), None, min_frames)
        except InvalidInput as exc:
            failures.append({"path": str(path), "clip": None, "field": exc.field, "reason": str(exc)})
            continue
        for r in results:
            if r.trajectory is None:
                reason = r.error.reason if r.error else "; ".join(x.message for x in r.rejections)
                field = r.error.field if r.error else (r.rejections[0].filter if r.rejections else None)
                failures.append({"path": str(path), "clip": r.name, "field": field, "reason": reason})
                continue
            traj = r.trajectory if args.output_fps is None else r.trajectory.resample(args.output_fps)
            name = _safe_name(r.name, taken)
            traj.save(args.out / f"{name}.npz")
            clips.append(
                {
                    "name": r.name,
                    "file": f"{name}.npz",
                    "source": traj.source,
                    "source_path": str(path),
                    "frames": traj.num_frames,
                    "fps": traj.fps,
                    "duration_s": traj.duration_s,
                    "metrics": r.metrics,
                }
            )
    report = {
        "schema": "dreamctl.retarget_report/1",
        "created_at": datetime.now(UTC).isoformat(),
        "format": args.format,
        "input": args.input,
        "files": len(files),
        "counts": {"clips": len(clips), "failed": len(failures)},
        "clips": clips,
        "failures": failures,
        "config": {
            "format_options": options.model_dump(mode="json"),
            "retarget": retarget_config_dict(config),
        },
    }
    atomic_write_json(args.out / "report.json", report)
    print(f"wrote {len(clips)} trajectory file(s) to {args.out}; {len(failures)} failure(s) in report.json")
    if not clips:
        first = failures[0]["reason"] if failures else "no clips"
        print(f"dreamctl: error: nothing succeeded ({first})", file=sys.stderr)
        return 1
    return 0


def _worker(args: argparse.Namespace) -> int:
    from services.common.settings import load_settings
    from services.retarget.service_config import RetargetServiceSettings
    from services.retarget.worker import run_worker

    settings = load_settings(RetargetServiceSettings)
    _service_logging(settings.log_level, "retarget-worker")
    if args.concurrency is not None and not 1 <= args.concurrency <= 64:
        raise InvalidInput("--concurrency", f"must be in 1..64, got {args.concurrency}")
    run_worker(settings, args.concurrency)
    return 0


def _preview(args: argparse.Namespace) -> int:
    from services.retarget.preview import render_preview

    _quiet_jax()
    path = render_preview(
        args.file,
        args.out,
        source=args.source,
        source_format=args.source_format,
        fps=args.fps,
        size=args.size,
        max_frames=args.max_frames,
    )
    print(f"wrote {path}")
    return 0


def _serve(args: argparse.Namespace) -> int:
    _service_logging(args.log_level, "retarget")
    return run_app("services.retarget.app:create_app", args)
