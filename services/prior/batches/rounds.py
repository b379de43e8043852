"""One round of a reference batch: draw task instances, sample, F_post, screen — and store it atomically.

A round is the unit of work a batch job repeats: round r of a batch draws ``n`` instances of the
task from ``rng([seed, r])``, samples them in one pass with per-row noise seeds ``(seed, r, j)``,
solves F_post with the instances' hand schedules and screens them (pre-filters → post-optimisation
→ filters, ``tasks.pipeline.screen``). Its accepted trajectories and counts are written into
``rounds/<r>/`` by a rename, so a round is stored whole or not at all, and a second execution of
the same round (a re-claimed job) keeps the first copy: nothing is lost or counted twice.
"""

from __future__ import annotations

import json
import secrets
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from protos.tasks import FilterSpec
from protos.trajectory import RobotTrajectory
from services.common.artifacts import atomic_write_json
from services.prior.sampling.guidance import GuidancePreset
from services.prior.sampling.pipeline import PriorPipeline
from services.prior.tasks.base import TaskTemplate

__all__ = ["RoundResult", "draw_round", "read_rounds", "round_files", "write_round"]

_ROUND = "{:05d}"


@dataclass
class RoundResult:
    """What one round produced."""

    round: int
    sampled: int
    accepted: list[RobotTrajectory]
    """Kept trajectories, in row order (meta: ``task``, ``filters``, ``batch``)."""
    rejections: dict[str, int]
    """Per filter: rejected clips that failed it."""
    timings: dict[str, float]
    values: dict[str, list[float]] = field(default_factory=dict)
    """Per filter: the value it measured on each clip it judged (for diagnosing rejections)."""

    def summary(self) -> dict[str, Any]:
        """JSON summary stored beside the trajectories."""
        return {
            "round": self.round,
            "sampled": self.sampled,
            "accepted": len(self.accepted),
            "rejections": self.rejections,
            "timings": self.timings,
            "values": self.values,
        }


def draw_round(
    pipe: PriorPipeline,
    template: TaskTemplate,
    preset: GuidancePreset,
    seed: int,
    r: int,
    n: int,
    num_frames: int,
    filters: Sequence[FilterSpec] | None = None,
) -> RoundResult:
    """Draw, sample, F_post and screen ``n`` instances of ``template`` (module doc).

    ``filters`` replace the template's post-optimisation filters (None: the template's).
    """
    import time

    import torch

    from services.prior.sampling.guidance import dense_hints
    from services.prior.sampling.postprocess import features_to_trajectories
    from services.prior.sampling.serving import filter_result, row_seed
    from services.prior.tasks.screening import screen

    t0 = time.perf_counter()
    rng = np.random.default_rng([seed, r])
    samples = [template.sample(rng, num_frames) for _ in range(n)]
    hints = [dense_hints(list(s.constraints), num_frames) for s in samples]
    gens = [torch.Generator().manual_seed(row_seed(seed, r, j)) for j in range(n)]
    out = pipe.sample(
        [s.text for s in samples],
        num_frames,
        preset,
        torch.stack([h for h, _ in hints]),
        torch.stack([m for _, m in hints]),
        gens,
    )
    t1 = time.perf_counter()
    trajs, _ = features_to_trajectories(
        out.features.numpy(),
        out.keypoints.numpy(),
        [s.text for s in samples],
        hand_state=np.stack([s.hand_state for s in samples]),
        hint=torch.stack([h for h, _ in hints]).numpy(),
        hint_mask=torch.stack([m for _, m in hints]).numpy(),
    )
    t2 = time.perf_counter()
    clips = screen(trajs, samples, filters=filters)
    accepted: list[RobotTrajectory] = []
    rejections: dict[str, int] = {}
    values: dict[str, list[float]] = {}
    for j, clip in enumerate(clips):
        verdicts = clip.pre_verdicts + clip.verdicts
        for v in verdicts:
            if v.value is not None and np.isfinite(v.value):
                values.setdefault(v.name, []).append(float(v.value))
        if clip.kept:
            meta = {
                **dict(clip.trajectory.meta),
                "filters": [filter_result(v).model_dump() for v in verdicts],
                "batch": {"round": r, "row": j, "seed": seed},
            }
            accepted.append(replace(clip.trajectory, meta=meta, source="dreamctl.prior.batch"))
            continue
        failed = [v.name for v in verdicts if not v.passed] or ["post_optimize"]
        for name in failed:
            rejections[name] = rejections.get(name, 0) + 1
    timings = {"sample_s": t1 - t0, "f_post_s": t2 - t1, "screen_s": time.perf_counter() - t2}
    return RoundResult(r, n, accepted, rejections, timings, values)


def _rounds_dir(work: Path) -> Path:
    return work / "rounds"


def write_round(work: Path, result: RoundResult) -> bool:
    """Store a round under ``work/rounds/<r>`` by one rename; False if it was already stored."""
    root = _rounds_dir(work)
    root.mkdir(parents=True, exist_ok=True)
    final = root / _ROUND.format(result.round)
    if final.exists():
        return False
    tmp = root / f".tmp-{_ROUND.format(result.round)}-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        for k, traj in enumerate(result.accepted):
            traj.save(tmp / f"{k:03d}.npz")
        atomic_write_json(tmp / "summary.json", result.summary())
        try:
            tmp.rename(final)
        except OSError:
            if final.exists():  # a duplicate execution stored it first: keep theirs
                return False
            raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return True


def read_rounds(work: Path) -> list[dict[str, Any]]:
    """Summaries of the stored rounds 0, 1, … (contiguous; a gap ends the list)."""
    out = []
    root = _rounds_dir(work)
    r = 0
    while (root / _ROUND.format(r) / "summary.json").is_file():
        out.append(json.loads((root / _ROUND.format(r) / "summary.json").read_text()))
        r += 1
    return out


def round_files(work: Path, r: int, accepted: int) -> list[Path]:
    """The accepted trajectory files of round ``r``, in row order."""
    return [_rounds_dir(work) / _ROUND.format(r) / f"{k:03d}.npz" for k in range(accepted)]
