"""Evaluation of the prior in robot space: the paper's metrics, OmniControl's, and filter pass rates.

``evaluate`` draws ``num_samples`` windows of a split (seeded), generates one clip per window with
the window's text and length — once text-only and once *controlled* (one keypoint, pelvis or a
wrist, held at a sparse random set of ground-truth keyframes, as OmniControl evaluates) — and
reports per row (``real``: the ground-truth windows themselves; ``text_only``; ``controlled``):

* FID, R-precision top-1/2/3, matching score and diversity in the embedding space of the
  project's robot-space evaluator (``services.prior.evaluation.embedding``; the HumanML3D evaluator is
  human-only and not available offline, so the numbers are not comparable to HumanML3D's);
* Control L2, Traj. err and Loc. err (OmniControl's definitions, 0.5 m);
* the G1 foot-skating ratio, and the fraction of samples passing the filters of the prior's one
  registry (``services.prior.filters.registry``) on their robot trajectories (F_post, as the server).

Definitions and thresholds: ``docs/prior.md`` ("Evaluation").
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from protos import embodiment as emb
from protos.errors import InvalidInput
from protos.metrics import foot_skating_ratio
from protos.motion import FEATURE_FPS, FEATURE_SLICES, MAX_FRAMES, decode_keypoints_np
from protos.trajectory import RobotTrajectory
from services.common.artifacts import atomic_write_json
from services.prior.evaluation.embedding import (
    Evaluator,
    diversity,
    frechet_distance,
    matching_score,
    r_precision,
)
from services.prior.filters.registry import Filter, FilterContext, FilterVerdict, run_filters
from services.prior.sampling.guidance import PRESETS
from services.prior.training.data import MotionClip

__all__ = [
    "DEFAULT_FILTERS",
    "REPORT_SCHEMA",
    "ROWS",
    "SOLE_BELOW_ANKLE_M",
    "EvalConfig",
    "EvalSample",
    "control_errors",
    "evaluate",
    "filter_verdicts",
    "g1_skating_ratio",
    "load_windows",
    "on_robot",
    "report_markdown",
    "run_eval",
]

log = logging.getLogger(__name__)

REPORT_SCHEMA = "dreamctl.prior_eval_report/1"
"""``schema`` of a report."""
ROWS = ("text_only", "controlled")
"""Generated rows ``evaluate`` can run (the ``real`` row is always reported)."""
SOLE_BELOW_ANKLE_M = -emb.FOOT_SOLE_POINTS["heel"][2]
"""The sole lies 0.037 m below the ``*_ankle_roll_link`` origin (the feature keypoint of a foot)
when the foot is flat; skating subtracts it so that the 5 cm contact height is a sole height."""
_FEET = (emb.FEATURE_KEYPOINT_NAMES.index("left_foot"), emb.FEATURE_KEYPOINT_NAMES.index("right_foot"))
_ROOT_Y = FEATURE_SLICES["root_y"].start
_KP = emb.FEATURE_KEYPOINT_NAMES


def control_errors(
    keypoints: Sequence[np.ndarray],
    hints: Sequence[np.ndarray],
    masks: Sequence[np.ndarray],
    threshold_m: float = 0.5,
) -> dict[str, float | int | None]:
    """OmniControl's spatial metrics, per sample then averaged over the samples with constraints.

    Args:
        keypoints: Per sample (N_i, 22, 3) generated keypoints, start frame, m.
        hints: Per sample (N_i, 22, 3) targets.
        masks: Per sample (N_i, 22) bool, True where constrained.
        threshold_m: Failure distance (OmniControl: 0.5 m).

    Returns:
        ``control_l2_m`` (mean L2 on constrained entries), ``traj_err`` (fraction of samples with
        *any* constrained entry farther than the threshold), ``loc_err`` (fraction of constrained
        entries farther than it) and ``samples``; the metrics are None when nothing is constrained.
    """
    l2, traj, loc = [], [], []
    for kp, hint, mask in zip(keypoints, hints, masks, strict=True):
        if not mask.any():
            continue
        d = np.linalg.norm(np.asarray(kp) - np.asarray(hint), axis=-1)[np.asarray(mask, bool)]
        l2.append(d.mean())
        traj.append(float((d > threshold_m).any()))
        loc.append(float((d > threshold_m).mean()))
    if not l2:
        return {"control_l2_m": None, "traj_err": None, "loc_err": None, "samples": 0}
    return {
        "control_l2_m": float(np.mean(l2)),
        "traj_err": float(np.mean(traj)),
        "loc_err": float(np.mean(loc)),
        "samples": len(l2),
    }


def g1_skating_ratio(keypoints: np.ndarray) -> float:
    """G1 foot-skating ratio of (N, 22, 3) start-frame keypoints at 20 fps (``protos.metrics``).

    The feet are the ankle-roll keypoints lowered by ``SOLE_BELOW_ANKLE_M``; a foot skates in a frame
    transition when its sole is below 5 cm in both frames and moves faster than 0.5 m/s; the
    denominator is the clip's actual N − 1 transitions.
    """
    feet = np.asarray(keypoints, np.float64)[:, _FEET].copy()
    feet[..., 2] -= SOLE_BELOW_ANKLE_M
    return foot_skating_ratio(feet, FEATURE_FPS)


@dataclass(frozen=True)
class EvalSample:
    """One evaluated clip (real or generated), trimmed to its length.

    Attributes:
        features: (N, 263) raw features.
        keypoints: (N, 22, 3) decoded keypoints, start frame, m.
        text: Its caption ("" for none).
        hint: (N, 22, 3) constraint targets, or None.
        hint_mask: (N, 22) bool, or None.
        trajectory: Its robot trajectory (``on_robot``), where the filters judge it.
    """

    features: np.ndarray
    keypoints: np.ndarray
    text: str = ""
    hint: np.ndarray | None = None
    hint_mask: np.ndarray | None = None
    trajectory: RobotTrajectory | None = None

    def constraint_distances(self) -> np.ndarray:
        """(K,) distances (m) of the K constrained entries (empty when unconstrained)."""
        if self.hint is None or self.hint_mask is None:
            return np.zeros(0)
        return np.linalg.norm(self.keypoints - self.hint, axis=-1)[self.hint_mask]


DEFAULT_FILTERS: tuple[Filter, ...] = (Filter("constraint_error"), Filter("root_height"), Filter("foot_slip"))
"""Task-free filters of the prior's one registry (``services.prior.filters.registry``, their thresholds live
there), run on each sample's robot trajectory (F_post, as the server solves it); the prior server
adds the task filters."""


def on_robot(samples: Sequence[EvalSample]) -> list[EvalSample]:
    """Each sample with its robot trajectory: F_post of its features, as ``/v1/samples`` solves them.

    ``postprocess.features_to_trajectories`` with the sample's constraints as robot targets; the
    samples of one length are solved together.
    """
    from services.prior.sampling.postprocess import features_to_trajectories

    out: list[EvalSample] = list(samples)
    by_length: dict[int, list[int]] = {}
    for i, sample in enumerate(samples):
        by_length.setdefault(len(sample.features), []).append(i)
    for ids in by_length.values():
        group = [samples[i] for i in ids]
        constrained = any(g.hint is not None for g in group)
        n = len(group[0].features)
        hint = np.stack([g.hint if g.hint is not None else np.zeros((n, 22, 3)) for g in group])
        mask = np.stack([g.hint_mask if g.hint_mask is not None else np.zeros((n, 22), bool) for g in group])
        trajs, _ = features_to_trajectories(
            np.stack([g.features for g in group]),
            np.stack([g.keypoints for g in group]),
            [g.text for g in group],
            hint=hint if constrained else None,
            hint_mask=mask if constrained else None,
        )
        for i, t in zip(ids, trajs, strict=True):
            out[i] = replace(samples[i], trajectory=t)
    return out


def filter_verdicts(sample: EvalSample, filters: Sequence[Filter]) -> list[FilterVerdict]:
    """The registry filters' verdicts on a sample's robot trajectory (``on_robot`` first)."""
    if sample.trajectory is None:
        raise ValueError("the sample has no robot trajectory: call on_robot first")
    ctx = FilterContext(sample.trajectory, hint=sample.hint, hint_mask=sample.hint_mask)
    return run_filters(filters, ctx)


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation options (stored in the report)."""

    num_samples: int = 32
    """Generated clips per row (windows drawn without replacement while the split lasts)."""
    batch_size: int = 16
    """Clips sampled together (one length per batch)."""
    preset: str = "fast"
    """Guidance preset (``services.prior.sampling.guidance.PRESETS``)."""
    seed: int = 0
    """Seeds the windows, captions, constraints, sampling noise and the metrics' draws."""
    rows: tuple[str, ...] = ROWS
    """Generated rows to run."""
    control_keypoints: tuple[str, ...] = ("pelvis",)
    """Each controlled sample constrains one of these keypoints, drawn at random."""
    control_frames: int = 5
    """Ground-truth keyframes per controlled sample (OmniControl's sparse density: 1, 2 or 5)."""
    error_threshold_m: float = 0.5
    """Traj. / Loc. err distance (OmniControl: 0.5 m)."""
    r_precision_pool: int = 32
    """Candidates per R-precision query (1 true + 31 distractors, as Guo et al.)."""
    diversity_pairs: int = 300
    """Random pairs for diversity (Guo et al.: 300)."""

    def validate(self) -> None:
        """Raise ``InvalidInput`` naming the CLI option of a bad value."""
        if self.num_samples < 2:
            raise InvalidInput(
                "--num-samples", f"must be ≥ 2 (FID needs a covariance), got {self.num_samples}"
            )
        if self.batch_size < 1:
            raise InvalidInput("--batch-size", f"must be ≥ 1, got {self.batch_size}")
        if self.preset not in PRESETS:
            raise InvalidInput("--preset", f"unknown preset {self.preset!r}; choose from {sorted(PRESETS)}")
        if not self.rows or set(self.rows) - set(ROWS):
            raise InvalidInput("--rows", f"choose from {list(ROWS)}, got {list(self.rows)}")
        bad = [k for k in self.control_keypoints if k not in emb.FEATURE_KEYPOINT_NAMES]
        if not self.control_keypoints or bad:
            raise InvalidInput("--control-keypoint", f"unknown or missing keypoint(s) {bad}")
        if self.control_frames < 1:
            raise InvalidInput("--control-frames", f"must be ≥ 1, got {self.control_frames}")


@dataclass
class _Plan:
    """What every row shares: the drawn windows, captions and constraints, and the reference embeddings.

    Attributes:
        windows: The drawn windows, one per sample.
        texts: Their captions ("" for none).
        gt: Their (N, 22, 3) ground-truth keypoints.
        hints: Their (N, 22, 3) controlled-row targets.
        masks: Their (N, 22) controlled-row masks.
        reference: (W, D) embeddings of every window of the split (FID's reference set).
        captions: The split's distinct captions, sorted.
        candidates: (C, D) their embeddings (R-precision's candidates).
    """

    windows: list[MotionClip]
    texts: list[str]
    gt: list[np.ndarray] = field(default_factory=list)
    hints: list[np.ndarray] = field(default_factory=list)
    masks: list[np.ndarray] = field(default_factory=list)
    reference: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    captions: list[str] = field(default_factory=list)
    candidates: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


def _plan(windows: Sequence[MotionClip], cfg: EvalConfig, evaluator: Evaluator) -> _Plan:
    rng = np.random.default_rng(cfg.seed)
    reps = -(-cfg.num_samples // len(windows))
    order = np.concatenate([rng.permutation(len(windows)) for _ in range(reps)])[: cfg.num_samples]
    chosen = [windows[int(i)] for i in order]
    plan = _Plan(chosen, [w.texts[int(rng.integers(len(w.texts)))] if w.texts else "" for w in chosen])
    for w in chosen:
        kp = decode_keypoints_np(w.features)
        name = cfg.control_keypoints[int(rng.integers(len(cfg.control_keypoints)))]
        mask = np.zeros(kp.shape[:2], bool)
        mask[rng.choice(len(kp), min(cfg.control_frames, len(kp)), replace=False), _KP.index(name)] = True
        plan.gt.append(kp)
        plan.hints.append(np.where(mask[..., None], kp, 0.0))
        plan.masks.append(mask)
    plan.reference = evaluator.embed_motions([w.features for w in windows])
    plan.captions = sorted({t for w in windows for t in w.texts if t})
    plan.candidates = evaluator.embed_texts(plan.captions)
    return plan


def _generate(pipe: Any, plan: _Plan, cfg: EvalConfig, controlled: bool, progress: bool) -> list[EvalSample]:
    """One sample per planned window: batches of one length, noise seeded by ``cfg.seed``."""
    gen = torch.Generator().manual_seed(cfg.seed)
    by_len: dict[int, list[int]] = {}
    for i, w in enumerate(plan.windows):
        by_len.setdefault(len(w.features), []).append(i)
    B = cfg.batch_size
    chunks = [(n, ids[s : s + B]) for n, ids in sorted(by_len.items()) for s in range(0, len(ids), B)]
    out: dict[int, EvalSample] = {}
    desc = f"prior eval {'controlled' if controlled else 'text-only'}"
    for n, ids in tqdm(chunks, desc=desc, disable=not progress):
        hint = mask = None
        if controlled:
            hint = torch.as_tensor(np.stack([plan.hints[i] for i in ids]), dtype=torch.float32)
            mask = torch.as_tensor(np.stack([plan.masks[i] for i in ids]))
        res = pipe.sample([plan.texts[i] for i in ids], n, PRESETS[cfg.preset], hint, mask, gen)
        for j, i in enumerate(ids):
            h, m = (plan.hints[i], plan.masks[i]) if controlled else (None, None)
            feats, kp = res.features[j].double().numpy(), res.keypoints[j].double().numpy()
            out[i] = EvalSample(feats, kp, plan.texts[i], h, m)
    return [out[i] for i in range(len(plan.windows))]


def _row(
    samples: Sequence[EvalSample],
    evaluator: Evaluator,
    plan: _Plan,
    cfg: EvalConfig,
    filters: Sequence[Filter],
) -> dict[str, Any]:
    """Every metric of one row (the same seeded draws for every row)."""
    x = evaluator.embed_motions([s.features for s in samples])
    index = {t: i for i, t in enumerate(plan.captions)}
    ids = np.array([index[s.text] if s.text else -1 for s in samples])
    has = ids >= 0
    rp = None
    mm = matching_score(x[has], plan.candidates[ids[has]]) if has.any() else None
    if has.any() and len(plan.captions) >= 2:
        rng = np.random.default_rng(cfg.seed + 1)
        hits, _ = r_precision(x[has], ids[has], plan.candidates, cfg.r_precision_pool, 3, rng)
        rp = {f"top{k + 1}": float(h) for k, h in enumerate(hits)}
    ctl = [
        (s.keypoints, s.hint, s.hint_mask) for s in samples if s.hint is not None and s.hint_mask is not None
    ]
    errors = control_errors(
        [c[0] for c in ctl], [c[1] for c in ctl], [c[2] for c in ctl], cfg.error_threshold_m
    )
    robot = on_robot(samples) if filters else samples
    passed = np.array([[v.passed for v in filter_verdicts(s, filters)] for s in robot], bool)
    passed = passed.reshape(len(samples), len(filters))
    pass_rates = {f.name: float(passed[:, k].mean()) for k, f in enumerate(filters)}
    return {
        "samples": len(samples),
        "samples_with_text": int(has.sum()),
        # FID needs two Gaussians: null (not an error) when the split has fewer than 2 windows
        "fid": frechet_distance(plan.reference, x) if len(plan.reference) >= 2 and len(x) >= 2 else None,
        "r_precision": rp,
        "matching_score": mm,
        "diversity": diversity(x, cfg.diversity_pairs, np.random.default_rng(cfg.seed + 2)),
        "skating_ratio": float(np.mean([g1_skating_ratio(s.keypoints) for s in samples])),
        "control_l2_m": errors["control_l2_m"],
        "traj_err": errors["traj_err"],
        "loc_err": errors["loc_err"],
        "controlled_samples": errors["samples"],
        "filters": {**pass_rates, "all": float(passed.all(axis=1).mean())},
    }


_NOTES = (
    "Embeddings come from the project's robot-space evaluator (services.prior.evaluation.embedding), not the "
    "HumanML3D evaluator (human-only, not available offline): values are not comparable to HumanML3D's.",
    "FID's reference is every window of the split; the real row's FID is the floor set by the sample "
    "size. Chance R-precision top-k is k / counts.r_precision_candidates.",
)


def evaluate(
    pipe: Any,
    evaluator: Evaluator,
    windows: Sequence[MotionClip],
    config: EvalConfig | None = None,
    filters: Sequence[Filter] = DEFAULT_FILTERS,
    meta: Mapping[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate a prior on the windows of a split (module doc).

    Args:
        pipe: A ``services.prior.sampling.pipeline.PriorPipeline``.
        evaluator: The robot-space evaluator.
        windows: The split's windows (raw (N, 263) features, N ≥ 2, and captions); FID's
            reference uses all of them, the rows ``num_samples`` drawn from them.
        config: Options.
        filters: Sample filters whose pass fractions are reported.
        meta: Extra top-level report fields (checkpoint, evaluator, dataset, split, ...).
        progress: Show progress bars.

    Returns:
        The JSON-ready report (``REPORT_SCHEMA``; docs/prior.md lists its keys).
    """
    cfg = config or EvalConfig()
    cfg.validate()
    if not windows or any(not 2 <= len(w.features) <= MAX_FRAMES for w in windows):
        raise InvalidInput("dataset", f"need ≥ 1 window, each of 2 to {MAX_FRAMES} frames")
    t0 = time.perf_counter()
    plan = _plan(windows, cfg, evaluator)
    real = [EvalSample(w.features, kp, t) for w, kp, t in zip(plan.windows, plan.gt, plan.texts, strict=True)]
    rows = {"real": _row(real, evaluator, plan, cfg, filters)}
    timings = {"real_s": time.perf_counter() - t0}
    for name in cfg.rows:
        t1 = time.perf_counter()
        samples = _generate(pipe, plan, cfg, name == "controlled", progress)
        t2 = time.perf_counter()
        rows[name] = _row(samples, evaluator, plan, cfg, filters)
        timings |= {f"sample_{name}_s": t2 - t1, f"metrics_{name}_s": time.perf_counter() - t2}
    timings["total_s"] = time.perf_counter() - t0
    counts = {
        "windows": len(windows),
        "windows_with_text": sum(1 for w in windows if any(w.texts)),
        "samples": cfg.num_samples,
        "samples_with_text": sum(1 for t in plan.texts if t),
        "captions": len(plan.captions),
        "r_precision_candidates": min(cfg.r_precision_pool, len(plan.captions)),
    }
    return {
        "schema": REPORT_SCHEMA,
        "created_at": datetime.now(UTC).isoformat(),
        **dict(meta or {}),
        "preset": cfg.preset,
        "guidance": PRESETS[cfg.preset].to_dict(),
        "config": asdict(cfg),
        "filters": [{"name": f.name, **f.resolved.model_dump()} for f in filters],
        "counts": counts,
        "rows": rows,
        "timings": timings,
        "notes": list(_NOTES),
    }


_COLUMNS = (
    ("FID ↓", "fid"),
    ("R@1 ↑", "top1"),
    ("R@2 ↑", "top2"),
    ("R@3 ↑", "top3"),
    ("MM-Dist ↓", "matching_score"),
    ("Diversity →", "diversity"),
    ("Control L2 (m) ↓", "control_l2_m"),
    ("Traj. err ↓", "traj_err"),
    ("Loc. err ↓", "loc_err"),
    ("Skating ↓", "skating_ratio"),
    ("Pass ↑", "pass"),
)


def report_markdown(report: Mapping[str, Any]) -> str:
    """A markdown table of a report's rows (– where a metric does not apply)."""
    lines = [
        "| row | samples | " + " | ".join(h for h, _ in _COLUMNS) + " |",
        "|---" * (len(_COLUMNS) + 2) + "|",
    ]
    for name, r in report["rows"].items():
        flat = {**r, **(r["r_precision"] or {}), "pass": r["filters"]["all"]}
        cells = ["–" if flat.get(k) is None else f"{flat[k]:.3f}" for _, k in _COLUMNS]
        lines.append(f"| {name} | {r['samples']} | " + " | ".join(cells) + " |")
    c = report["counts"]
    lines += [
        "",
        f"Preset `{report['preset']}`; {c['windows']} windows, {c['captions']} caption(s); R-precision over "
        f"{c['r_precision_candidates']} candidates; {report['timings']['total_s']:.1f} s.",
    ]
    return "\n".join(lines) + "\n"


def load_windows(dataset: Path, split: str | None) -> list[MotionClip]:
    """The windows of a robot-space dataset's split as clips (features trimmed to their length)."""
    if not (Path(dataset) / "manifest.json").is_file():
        raise InvalidInput("--dataset", f"{dataset} is not a robot-space dataset (no manifest.json)")
    from protos.robot_dataset import RobotSpaceDataset

    clips = [
        MotionClip(s.features[: s.length], tuple(dict.fromkeys(t.text for t in s.texts if t.text)))
        for s in RobotSpaceDataset(dataset, split=split)
    ]
    clips = [c for c in clips if len(c.features) >= 2]
    if not clips:
        raise InvalidInput("--split", f"split {split!r} of {dataset} has no windows")
    return clips


def run_eval(
    checkpoint: Path,
    evaluator: Path,
    windows: Sequence[MotionClip],
    out: Path,
    config: EvalConfig | None = None,
    filters: Sequence[Filter] = DEFAULT_FILTERS,
    meta: Mapping[str, Any] | None = None,
    progress: bool = True,
    device: str = "cpu",
    mixed_precision: bool = False,
) -> dict[str, Any]:
    """Load a checkpoint and an evaluator, ``evaluate``, write ``out`` (JSON) and its ``.md`` table.

    The prior samples on ``device`` (``load_pipeline``); the small embedding evaluator and F_post
    run on the CPU.
    """
    from services.prior.evaluation.embedding import load_evaluator
    from services.prior.sampling.pipeline import load_pipeline

    (config or EvalConfig()).validate()
    t0 = time.perf_counter()
    ev = load_evaluator(Path(evaluator))
    pipe = load_pipeline(Path(checkpoint), device=device, mixed_precision=mixed_precision)
    load_s = time.perf_counter() - t0
    info = {
        "checkpoint": str(checkpoint),
        "evaluator": {"path": str(evaluator), **ev.meta},
        **dict(meta or {}),
    }
    report = evaluate(pipe, ev, windows, config, filters, info, progress)
    report["timings"] = {"load_s": load_s, **report["timings"]}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, report)
    out.with_suffix(".md").write_text(report_markdown(report))
    log.info("wrote %s", out)
    return report
