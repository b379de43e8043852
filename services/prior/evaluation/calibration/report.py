"""The baseline experiment end to end and its report.

Ours vs the calibrated human model on the same prompts. Part of
``services.prior.evaluation.calibration``.
"""

from __future__ import annotations

import logging
import os
import platform
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from protos.errors import InvalidInput
from services.prior.evaluation.calibration.method import (
    CalibConfig,
    _calibrate,
    _hints,
    _metrics,
    _robot,
    default_scales,
)

__all__ = ["REPORT_SCHEMA", "report_markdown", "run_baseline", "run_files"]

log = logging.getLogger(__name__)


REPORT_SCHEMA = "dreamctl.prior_baseline_calib/1"
"""``schema`` of the report."""


_NOTES = (
    "FID uses the project's robot-space evaluator (services.prior.evaluation.embedding) on robot features of "
    "the kept trajectories against every window of the dataset; with the tiny demo data (tens of "
    "windows, one sample per prompt) it is noisy: compare methods run together, not across runs.",
    "Control L2: mean distance of the robot's keypoints (FK) to the robot-space constraints on the "
    "constrained entries, before post-optimisation; valid % counts kept trajectories passing every "
    "task filter after post-optimisation (services.prior.tasks.screening.screen).",
    "samples_per_valid: candidates drawn (prompt calibration: one per scale per prompt; the robot "
    "model: one per prompt) divided by valid trajectories; null when none is valid.",
)


def run_baseline(
    robot_pipe: Any,
    human_pipe: Any,
    evaluator: Any,
    reference_features: Sequence[np.ndarray],
    retarget_scale: float,
    config: CalibConfig | None = None,
    meta: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Run both methods on the same prompts and seeds and report them side by side.

    Args:
        robot_pipe: The robot-space prior (``services.prior.sampling.pipeline.PriorPipeline``).
        human_pipe: The human-space model (same class, human features).
        evaluator: The robot-space evaluator (``services.prior.evaluation.embedding.Evaluator``).
        reference_features: Raw robot features of the dataset's windows (FID's reference).
        retarget_scale: Human → robot scale of the human model's subjects.
        config: Options.
        meta: Extra top-level report fields.

    Returns:
        The JSON-ready report (``REPORT_SCHEMA``; keys in docs/prior.md).
    """
    from services.prior.sampling.guidance import PRESETS
    from services.prior.tasks import get_task

    cfg = config or CalibConfig()
    cfg.validate()
    if not retarget_scale > 0:
        raise InvalidInput("retarget_scale", f"must be > 0, got {retarget_scale}")
    scales = cfg.scales or default_scales(retarget_scale)
    template = get_task(cfg.task)
    samples = [template.sample(cfg.seed + p, cfg.num_frames) for p in range(cfg.num_prompts)]
    hint, mask = _hints(samples)
    t0 = time.perf_counter()
    reference = evaluator.embed_motions(list(reference_features))
    calib = _calibrate(human_pipe, samples, hint, mask, scales, retarget_scale, cfg)
    robot, robot_best = _robot(robot_pipe, samples, hint, mask, cfg)
    methods = {
        "prompt_calib": _metrics(calib, samples, hint, mask, evaluator, reference, cfg),
        "pre_retarget": _metrics(robot, samples, hint, mask, evaluator, reference, cfg),
    }
    if cfg.robot_best_of > 1:
        methods["pre_retarget_best_of"] = _metrics(robot_best, samples, hint, mask, evaluator, reference, cfg)
    prompts = [
        {
            "index": p,
            "seed": cfg.seed + p,
            "params": s.instance.params,
            "events": s.instance.events,
            "prompt_calib": calib.per_prompt[p],
            "pre_retarget": robot.per_prompt[p],
            **({"pre_retarget_best_of": robot_best.per_prompt[p]} if cfg.robot_best_of > 1 else {}),
        }
        for p, s in enumerate(samples)
    ]
    import torch

    return {
        "schema": REPORT_SCHEMA,
        "created_at": datetime.now(UTC).isoformat(),
        **dict(meta or {}),
        "task": cfg.task,
        "text": template.text,
        "config": asdict(cfg),
        "guidance": PRESETS[cfg.preset].to_dict(),
        "retarget_scale": retarget_scale,
        "height_ratio": 1.0 / retarget_scale,
        "scales": list(scales),
        "reference_windows": len(reference),
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
        },
        "methods": methods,
        "prompts": prompts,
        "total_s": time.perf_counter() - t0,
        "notes": list(_NOTES),
    }


def run_files(
    checkpoint: Path,
    human_checkpoint: Path,
    evaluator: Path,
    reference_features: Sequence[np.ndarray],
    retarget_scale: float,
    config: CalibConfig,
    out: Path,
    meta: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Load both models and the evaluator, ``run_baseline``, write ``out`` (JSON) and its ``.md`` table."""
    from services.common.artifacts import atomic_write_json
    from services.prior.evaluation.embedding import load_evaluator
    from services.prior.sampling.pipeline import load_pipeline

    t0 = time.perf_counter()
    robot, human, ev = load_pipeline(checkpoint), load_pipeline(human_checkpoint), load_evaluator(evaluator)
    info = {
        "checkpoint": str(checkpoint),
        "human_checkpoint": str(human_checkpoint),
        "evaluator": {"path": str(evaluator), **ev.meta},
        **dict(meta or {}),
        "load_s": time.perf_counter() - t0,
    }
    report = run_baseline(robot, human, ev, reference_features, retarget_scale, config, info)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, report)
    out.with_suffix(".md").write_text(report_markdown(report))
    log.info("wrote %s", out)
    return report


_ROWS = (
    ("Prompt-Calib. (human model, best of the scales)", "prompt_calib"),
    ("Pre-retargeting (robot model, 1 sample)", "pre_retarget"),
    ("Pre-retargeting (robot model, best of n)", "pre_retarget_best_of"),
)


def _fmt(value: Any, digits: int = 3) -> str:
    return "–" if value is None else f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def report_markdown(report: Mapping[str, Any]) -> str:
    """The comparison table of a report (one row per method)."""
    head = (
        "| Method | FID ↓ | Ctrl L2 (m) ↓ | Valid Traj. (%) ↑ | samples / valid ↓ "
        "| samples drawn | wall (s) |\n"
        "|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for label, key in _ROWS:
        if key not in report["methods"]:
            continue
        m = report["methods"][key]
        lines.append(
            f"| {label} | {_fmt(m['fid'])} | {_fmt(m['control_l2_m'])} | {_fmt(m['valid_pct'], 1)} | "
            f"{_fmt(m['samples_per_valid'], 1)} | {m['samples_drawn']} | {_fmt(m['wall_s'], 1)} |"
        )
    return head + "\n".join(lines) + "\n"
