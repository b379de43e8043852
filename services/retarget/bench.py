"""``dreamctl bench retarget``: our retargeter against a per-frame mink IK reference, one clip, one run.

Both methods get the same input: the clip resampled to ``RetargetConfig.fps``, the 13
correspondences of ``protos.embodiment.RETARGET_CORRESPONDENCES``, one fixed scale
``ROBOT_HEIGHT_M / subject height`` and the clip's floor (z = 0). Ours (``Retargeter``) may refine
the scale; its keypoint error is reported against the same fixed-scale source as the reference's
(``kp_err_*``) and against its own scale (``kp_err_own_scale_m``). Every metric of both methods
comes from one function, ``evaluate``: ``Retargeter.measure`` (our JAX FK; skating via
``protos.metrics.foot_skating_ratio`` on each foot's lowest sole point) plus
``skate_sole_points``, the same ratio on all four heel/toe points, which is free of the jumps of
the lowest point between heel and toe.

Speed is frames per CPU-second of the process (``time.process_time``, all threads: XLA uses
several), "fps per core"; wall-clock fps beside it. The first call of ours includes JAX
compilation (or a load from the persistent cache), reported as ``first_call_s``/``compile_s``;
the speed is the best of ``repeats`` warm calls, for the reference likewise (the machine may be
shared, the best call is the least disturbed one). The output is one JSON line per method and a
last line with the summary keys of issue 3. The reference runs a fixed number of ``solve_ik``
steps per frame (the issue's "~10"); the CLI also runs it with GMR's own stopping rule (stop when
the error improves by < 1 mm), reported beside it (``mink_reference_gmr_stop``), because that is
the reference's fastest honest setting.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from services.cli.groups import subgroup

if TYPE_CHECKING:  # pragma: no cover
    from protos.human import HumanClip
    from protos.trajectory import RobotTrajectory
    from services.retarget.config import RetargetConfig
    from services.retarget.reference_mink import MinkReference, MinkReferenceConfig
    from services.retarget.retargeter import Retargeter

__all__ = ["DEFAULT_REPEATS", "evaluate", "load_clip", "machine_info", "register_bench", "run_benchmark"]

log = logging.getLogger(__name__)

DEFAULT_REPEATS = 3
"""Warm calls timed per method; the best one is reported (the median beside it)."""


def machine_info() -> dict[str, Any]:
    """CPU model, usable cores and library versions of this machine."""
    from importlib import metadata

    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    versions = {}
    for package in ("jax", "jaxlib", "mujoco", "mink", "daqp", "numpy"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return {"cpu": model, "nproc": cores, "python": platform.python_version(), **versions}


def load_clip(
    fmt: str,
    path: str | os.PathLike[str],
    fps: float,
    options: dict[str, Any] | None = None,
    crop_s: float | None = None,
) -> HumanClip:
    """The first clip of a file, resampled to ``fps`` and optionally cropped to its first seconds.

    Raises:
        InvalidInput: Unreadable file or a format that yields robot trajectories.
    """
    from protos.errors import InvalidInput
    from services.retarget.formats import read_human_clips

    clips = read_human_clips(fmt, path, options)
    if not clips:
        raise InvalidInput("input", f"{path}: no clip (text keywords matched nothing?)")
    if len(clips) > 1:
        log.info("%s holds %d clips; benchmarking the first, %s", path, len(clips), clips[0].name)
    clip = clips[0].resample(fps) if clips[0].fps != fps else clips[0]
    if crop_s is not None:
        clip = clip.segment(0.0, crop_s, name=clip.name)
    return clip


def evaluate(retargeter: Retargeter, traj: RobotTrajectory, fixed_source: np.ndarray) -> dict[str, Any]:
    """The metrics of one method's trajectory (the same function for both methods).

    Args:
        retargeter: Supplies ``measure`` (our FK and metric definitions).
        traj: The trajectory (``meta["retarget_scale"]`` = the scale the method used).
        fixed_source: (T, 13, 3) source joints times the fixed scale, m.

    Returns:
        ``Retargeter.measure`` fields (``kp_err_mean_m``, ``skate_ratio``, ...) plus
        ``skate_sole_points`` and ``joint_acc_mean_radps2`` (mean absolute joint acceleration, a
        smoothness figure).
    """
    from protos import embodiment as emb
    from protos.metrics import foot_skating_ratio
    from services.common.kinematics.keypoints import frame_poses

    out: dict[str, Any] = retargeter.measure(traj, fixed_source).as_dict()
    feet = ("left_ankle_roll_link", "right_ankle_roll_link")
    pos, rot = frame_poses(feet, traj.root_pos, traj.root_quat, traj.joint_pos)
    sole = np.array([emb.FOOT_SOLE_POINTS["heel"], emb.FOOT_SOLE_POINTS["toe"]])
    points = pos[:, :, None] + np.einsum("tfij,pj->tfpi", rot, sole)
    out["skate_sole_points"] = foot_skating_ratio(points.reshape(len(points), 4, 3), traj.fps)
    acc = np.abs(np.diff(traj.joint_pos, 2, axis=0)) * traj.fps**2 if traj.num_frames > 2 else np.zeros(1)
    out["joint_acc_mean_radps2"] = float(acc.mean())
    return out


def _timed(fn: Callable[[], Any], repeats: int) -> tuple[Any, dict[str, float]]:
    """Call ``fn`` 1 + ``repeats`` times; CPU and wall seconds of the first and the warm calls."""
    c0, w0 = time.process_time(), time.perf_counter()
    result = fn()
    first_cpu, first_wall = time.process_time() - c0, time.perf_counter() - w0
    cpu, wall = [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        result = fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    best = int(np.argmin(cpu)) if cpu else 0
    return result, {
        "first_call_cpu_s": first_cpu,
        "first_call_s": first_wall,
        "cpu_s": cpu[best] if cpu else first_cpu,
        "wall_s": wall[best] if wall else first_wall,
        "cpu_s_median": statistics.median(cpu) if cpu else first_cpu,
    }


def _line(method: str, frames: int, t: dict[str, float], metrics: dict[str, Any]) -> dict[str, Any]:
    return {
        "method": method,
        "frames": frames,
        "fps_per_core": frames / t["cpu_s"],
        "fps_per_core_median": frames / t["cpu_s_median"],
        "fps_wall": frames / t["wall_s"],
        **t,
        "compile_s": max(0.0, t["first_call_s"] - t["wall_s"]),
        **metrics,
    }


def _run_reference(
    ours: Retargeter,
    ref: MinkReference,
    name: str,
    clip: HumanClip,
    fixed: np.ndarray,
    scale: float,
    repeats: int,
) -> dict[str, Any]:
    from protos.trajectory import RobotTrajectory

    solution, t_ref = _timed(lambda: ref.retarget(fixed, ours.config.fps), repeats)
    traj = RobotTrajectory(
        fps=ours.config.fps,
        root_pos=solution.root_pos,
        root_quat=solution.root_quat,
        joint_pos=solution.joint_pos,
        source=clip.source,
        meta={"name": clip.name, "retarget_scale": scale},
    )
    line = _line(name, clip.num_frames, t_ref, evaluate(ours, traj, fixed))
    line["kp_err_own_scale_m"] = line["kp_err_mean_m"]
    line["kp_err_max_own_scale_m"] = line["kp_err_max_m"]
    line["iterations_per_frame"] = float(np.mean(solution.iterations))
    line["settings"] = dataclasses.asdict(ref.config)
    return line


def run_benchmark(
    clip: HumanClip,
    config: RetargetConfig | None = None,
    reference: MinkReferenceConfig | None = None,
    repeats: int = DEFAULT_REPEATS,
    gmr_stop_m: float | None = None,
) -> list[dict[str, Any]]:
    """Run both methods on one clip and compare them.

    Args:
        clip: The input, already at ``config.fps`` (see ``load_clip``).
        config: Our settings; ``RetargetConfig()`` by default.
        reference: The mink reference's settings; ``MinkReferenceConfig()`` by default.
        repeats: Warm calls timed per method (≥ 1).
        gmr_stop_m: Also run the reference with GMR's stopping rule (a frame's iterations end
            when the summed position error improves by less than this, m; GMR uses 1e-3) as a
            third method, ``mink_reference_gmr_stop``; the issue's targets stay against the
            fixed-iteration reference.

    Returns:
        ``[ours, reference, (gmr_stop,) summary]`` JSON-ready dicts; the summary has the keys of issue 3
        (``ours_fps_per_core``, ``ref_fps_per_core``, ``ratio_fps``, ``ours_kp_err_m``,
        ``ref_kp_err_m``, ``ours_skate``, ``ref_skate``, ``ours_limit_violations``) and more.
    """
    from protos import embodiment as emb
    from protos.human import REQUIRED_HUMAN_JOINTS
    from services.retarget.config import RetargetConfig
    from services.retarget.reference_mink import MinkReference, MinkReferenceConfig
    from services.retarget.retargeter import Retargeter

    config = config or RetargetConfig()
    if not math.isclose(clip.fps, config.fps):
        clip = clip.resample(config.fps)
    repeats = max(1, int(repeats))
    scale = emb.ROBOT_HEIGHT_M / (clip.subject_height or config.default_human_height_m)
    fixed = clip.joints(REQUIRED_HUMAN_JOINTS) * scale
    T = clip.num_frames

    ours = Retargeter(config)
    results, t_ours = _timed(lambda: ours.retarget([clip]), repeats)
    ours_line = _line("ours", T, t_ours, evaluate(ours, results[0].trajectory, fixed))
    ours_line["kp_err_own_scale_m"] = results[0].metrics.kp_err_mean_m
    ours_line["kp_err_max_own_scale_m"] = results[0].metrics.kp_err_max_m

    ref_line = _run_reference(ours, MinkReference(reference), "mink_reference", clip, fixed, scale, repeats)
    gmr_line = None
    if gmr_stop_m is not None:
        early = dataclasses.replace(reference or MinkReferenceConfig(), min_improvement_m=gmr_stop_m)
        gmr_line = _run_reference(
            ours, MinkReference(early), "mink_reference_gmr_stop", clip, fixed, scale, repeats
        )

    ratio = {k: ours_line[k] / ref_line[k] for k in ("fps_per_core", "fps_wall")}
    for line, other in ((ours_line, ref_line), (ref_line, ours_line)):
        line["ratio_fps_per_core_vs_other"] = line["fps_per_core"] / other["fps_per_core"]
    summary: dict[str, Any] = {
        "clip": clip.name,
        "frames": T,
        "fps": config.fps,
        "seconds": clip.duration_s,
        "fixed_scale": scale,
        "ours_fps_per_core": ours_line["fps_per_core"],
        "ref_fps_per_core": ref_line["fps_per_core"],
        "ratio_fps": ratio["fps_per_core"],
        "ratio_fps_wall": ratio["fps_wall"],
        "ours_kp_err_m": ours_line["kp_err_mean_m"],
        "ref_kp_err_m": ref_line["kp_err_mean_m"],
        "ratio_kp_err": ours_line["kp_err_mean_m"] / ref_line["kp_err_mean_m"],
        "ours_kp_err_own_scale_m": ours_line["kp_err_own_scale_m"],
        "ours_kp_err_max_m": ours_line["kp_err_max_m"],
        "ref_kp_err_max_m": ref_line["kp_err_max_m"],
        "ours_skate": ours_line["skate_ratio"],
        "ref_skate": ref_line["skate_ratio"],
        "ours_skate_sole_points": ours_line["skate_sole_points"],
        "ref_skate_sole_points": ref_line["skate_sole_points"],
        "ours_limit_violations": ours_line["limit_violations"],
        "ref_limit_violations": ref_line["limit_violations"],
        "ours_velocity_violations": ours_line["velocity_violations"],
        "ref_velocity_violations": ref_line["velocity_violations"],
        "ours_joint_acc_mean_radps2": ours_line["joint_acc_mean_radps2"],
        "ref_joint_acc_mean_radps2": ref_line["joint_acc_mean_radps2"],
        "ours_penetration_m": ours_line["penetration_m"],
        "ref_penetration_m": ref_line["penetration_m"],
        "ours_compile_s": ours_line["compile_s"],
        "targets": {
            "fps_ratio_ge_3": ratio["fps_per_core"] >= 3.0,
            "kp_err_le_ref": ours_line["kp_err_mean_m"] <= ref_line["kp_err_mean_m"],
            "skate_lt_ref": ours_line["skate_ratio"] < ref_line["skate_ratio"],
            "zero_limit_violations": ours_line["limit_violations"] == 0,
        },
        "machine": machine_info(),
    }
    if gmr_line is None:
        return [ours_line, ref_line, summary]
    summary["gmr_stop_fps_per_core"] = gmr_line["fps_per_core"]
    summary["ratio_fps_vs_gmr_stop"] = ours_line["fps_per_core"] / gmr_line["fps_per_core"]
    summary["gmr_stop_iterations_per_frame"] = gmr_line["iterations_per_frame"]
    summary["gmr_stop_kp_err_m"] = gmr_line["kp_err_mean_m"]
    summary["gmr_stop_skate"] = gmr_line["skate_ratio"]
    summary["gmr_stop_penetration_m"] = gmr_line["penetration_m"]
    return [ours_line, ref_line, gmr_line, summary]


def _bench(args: argparse.Namespace) -> int:
    from protos.errors import InvalidInput
    from services.retarget.config import RetargetConfig
    from services.retarget.items import parse_retarget_config
    from services.retarget.reference_mink import MinkReferenceConfig

    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)
    if not args.no_cache:
        from services.common.settings import load_settings
        from services.retarget.jit_cache import enable_compilation_cache
        from services.retarget.service_config import RetargetServiceSettings

        enable_compilation_cache(load_settings(RetargetServiceSettings).compilation_cache)
    try:
        overrides = json.loads(args.retarget_config) if args.retarget_config else {}
    except json.JSONDecodeError as exc:
        raise InvalidInput("--retarget-config", f"not JSON ({exc})") from None
    config = parse_retarget_config(overrides, "--retarget-config") if overrides else RetargetConfig()
    options = {k: v for k, v in {"fps": args.fps, "subject_height": args.subject_height}.items() if v}
    clip = load_clip(args.format, args.input, config.fps, options, args.crop_s)
    ref = MinkReferenceConfig(iterations=args.ref_iterations)
    lines = run_benchmark(clip, config, ref, args.repeats, args.gmr_stop_m or None)
    lines[-1]["cache"] = not args.no_cache
    text = "\n".join(json.dumps(line, default=float) for line in lines)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


def register_bench(sub: argparse._SubParsersAction) -> None:
    """Add ``dreamctl bench retarget`` to the shared ``bench`` group (``cli_groups.subgroup``)."""
    p = subgroup(sub, "bench", "run a service's benchmark against its reference").add_parser(
        "retarget", help="our retargeter vs per-frame mink IK (GMR's approach) on one clip"
    )
    p.add_argument("--format", required=True, help="ingest format of --input (e.g. mocap53)")
    p.add_argument("--input", required=True, help="one clip file")
    p.add_argument("--fps", type=float, default=None, help="frame rate of the file, where it lacks one")
    p.add_argument("--subject-height", type=float, default=None, help="subject height, m")
    p.add_argument("--crop-s", type=float, default=None, help="use only the first seconds of the clip")
    p.add_argument("--repeats", type=int, default=DEFAULT_REPEATS, help="warm calls timed per method")
    p.add_argument("--ref-iterations", type=int, default=10, help="mink solve_ik steps per frame")
    p.add_argument(
        "--gmr-stop-m",
        type=float,
        default=1e-3,
        help="also run the reference with GMR's early stop at this error improvement, m (0: skip)",
    )
    p.add_argument(
        "--retarget-config", default=None, help="RetargetConfig overrides as JSON (default: the defaults)"
    )
    p.add_argument("--no-cache", action="store_true", help="no persistent JAX cache: time a cold compile")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON lines here")
    p.set_defaults(func=_bench)
