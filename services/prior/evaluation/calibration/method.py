"""The prompt-calibration method, and the metrics of a method.

Sample the human model with scaled constraints, retarget each candidate with the shared solver,
keep the closest. Part of ``services.prior.evaluation.calibration``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from protos import embodiment as emb
from protos.errors import InvalidInput
from protos.motion import MAX_FRAMES
from services.prior.evaluation.calibration.data import _FEATURE_FRAMES, _HUMAN_IDX

__all__ = ["SCALE_GRID", "CalibConfig", "control_l2", "default_scales", "retarget_human", "robot_keypoints"]

log = logging.getLogger(__name__)


SCALE_GRID: tuple[float, ...] = (0.85, 0.925, 1.0, 1.075, 1.15)
"""Default search grid, as multiples of the human/robot height ratio (±15 % in 7.5 % steps)."""


@dataclass(frozen=True)
class CalibConfig:
    """Options of a baseline run (stored in the report)."""

    task: str = "pick"
    """Task template whose prompts are used (``services.prior.tasks.TASKS``)."""
    num_prompts: int = 16
    """Task instances drawn (prompt p uses the template's ``sample(seed + p)``)."""
    num_frames: int | None = None
    """Clip length at 20 fps; None: the template's."""
    scales: tuple[float, ...] = ()
    """Prompt scale factors (human / robot); empty: the height ratio × ``SCALE_GRID``."""
    preset: str = "fast"
    """Guidance preset of both models (``services.prior.sampling.guidance.PRESETS``)."""
    seed: int = 0
    """Seeds the prompts and the sampling noise (prompt p: ``seed + p``, both methods)."""
    robot_best_of: int = 1
    """> 1: also report the robot-space prior keeping the best of this many candidates per prompt
    (the same sample budget as the calibration when it equals the number of scales)."""
    batch_size: int = 8
    """Clips per retargeting / F_post solve (padded; one compilation)."""
    retarget_iterations: int | None = None
    """Override the retargeting solver's Adam iterations (tests); None: the shared default."""
    f_post_iterations: int | None = None
    """Override F_post's iterations (tests); None: ``PostConfig``'s."""
    post_opt_iterations: int | None = None
    """Override the post-optimisation's iterations (tests); None: ``PostOptConfig``'s."""

    def validate(self) -> None:
        """Raise ``InvalidInput`` naming the CLI flag of a bad value."""
        from services.prior.sampling.guidance import PRESETS
        from services.prior.tasks import TASKS

        if self.task not in TASKS:
            raise InvalidInput("--task", f"unknown task {self.task!r}; known: {', '.join(TASKS)}")
        task = TASKS[self.task]
        if self.num_frames is not None and not task.min_num_frames <= self.num_frames <= MAX_FRAMES:
            raise InvalidInput(
                "--num-frames",
                f"{self.task} needs {task.min_num_frames} to {MAX_FRAMES} frames, got {self.num_frames}",
            )
        if not 1 <= self.num_prompts <= 1000:
            raise InvalidInput("--num-prompts", f"must be in [1, 1000], got {self.num_prompts}")
        if any(not (np.isfinite(s) and 0.2 <= s <= 5.0) for s in self.scales):
            raise InvalidInput("--scales", f"factors must be finite and in [0.2, 5], got {list(self.scales)}")
        if self.preset not in PRESETS:
            raise InvalidInput("--preset", f"unknown preset {self.preset!r}; choose from {sorted(PRESETS)}")
        if not 1 <= self.robot_best_of <= 64:
            raise InvalidInput("--robot-best-of", f"must be in [1, 64], got {self.robot_best_of}")
        if self.batch_size < 1:
            raise InvalidInput("--batch-size", f"must be >= 1, got {self.batch_size}")
        for name in ("retarget_iterations", "f_post_iterations", "post_opt_iterations"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise InvalidInput(f"--{name.replace('_', '-')}", f"must be >= 1, got {value}")


def default_scales(retarget_scale: float, grid: Sequence[float] = SCALE_GRID) -> tuple[float, ...]:
    """The search grid around the height ratio subject height / robot height = 1 / retarget scale."""
    return tuple(round(g / retarget_scale, 4) for g in grid)


def control_l2(keypoints: np.ndarray, hint: np.ndarray, mask: np.ndarray) -> float:
    """Mean L2 distance (m) over constrained entries: (N, 22, 3) keypoints, targets, (N, 22) mask."""
    d = np.linalg.norm(np.asarray(keypoints) - np.asarray(hint), axis=-1)
    m = np.asarray(mask, bool)
    return float(d[m].mean()) if m.any() else 0.0


def robot_keypoints(traj: Any) -> np.ndarray:
    """(N, 22, 3) feature keypoints of a RobotTrajectory by FK, in its frame."""
    from services.common.kinematics.keypoints import frame_poses

    pos, _ = frame_poses(_FEATURE_FRAMES, traj.root_pos, traj.root_quat, traj.joint_pos)
    return np.asarray(pos)


def retarget_human(
    keypoints: np.ndarray,
    retarget_scale: float,
    texts: Sequence[str],
    batch_size: int = 8,
    iterations: int | None = None,
) -> list[Any]:
    """Retarget generated human clips (start frame, human scale) to G1 trajectories at 20 fps.

    The 13 retargeting joints are tracked with the shared weights and solver
    (``services.common.kinematics.retarget``), the scale starting at ``retarget_scale`` (the
    training subjects'), source contacts from the ankles (``retarget.foot_contacts``), batches of
    ``batch_size`` clips padded to one shape.

    Args:
        keypoints: (B, N, 22, 3) decoded human keypoints, m.
        retarget_scale: Human → robot length scale.
        texts: (B,) prompts stored in the trajectories.
        batch_size: Clips per solve.
        iterations: Override the solver's Adam iterations.

    Returns:
        One RobotTrajectory per clip (20 fps, the clip's start frame scaled to the robot).
    """
    from protos.motion import FEATURE_FPS
    from protos.rotations import mat_to_quat_np
    from protos.trajectory import RobotTrajectory
    from services.common.kinematics import retarget as shared

    kp = np.asarray(keypoints, np.float64)
    B, N = kp.shape[:2]
    g = emb.g1()
    options = shared.default_solver_options()
    if iterations is not None:
        options = replace(options, iterations=iterations)
    q_nominal = g.lock_waist(g.default_pos) if options.lock_waist else g.default_pos
    ankles = [emb.FEATURE_KEYPOINT_NAMES.index(n) for n in ("left_ankle", "right_ankle")]
    out: list[Any] = []
    for start in range(0, B, batch_size):
        rows = list(range(start, min(B, start + batch_size)))
        pad = rows + [rows[0]] * (batch_size - len(rows))
        target = kp[pad][:, :, _HUMAN_IDX]
        contact = np.stack([shared.foot_contacts(kp[r][:, ankles], FEATURE_FPS) for r in pad])
        mask = np.zeros((batch_size, N), np.float32)
        mask[: len(rows)] = 1.0
        sol = shared.solve_retarget(
            target,
            mask,
            contact,
            np.full(batch_size, np.log(retarget_scale), np.float32),
            np.arange(batch_size),
            q_nominal,
            FEATURE_FPS,
            options=options,
        )
        for i, r in enumerate(rows):
            out.append(
                RobotTrajectory(
                    fps=FEATURE_FPS,
                    root_pos=sol.root_pos[i],
                    root_quat=mat_to_quat_np(sol.root_rot[i]),
                    joint_pos=np.clip(sol.q[i], g.pos_lower, g.pos_upper),
                    text=texts[r],
                    source="dreamctl.prior.baseline_calib",
                    meta={"frame": "start", "retarget_scale": float(sol.scale[i])},
                )
            )
    return out


@dataclass
class _Method:
    """What one method produced: a kept trajectory per prompt and how it got there."""

    trajectories: list[Any]
    control_l2: list[float]
    drawn: int
    generate_s: float
    per_prompt: list[dict[str, Any]]


def _hints(samples: Sequence[Any]) -> tuple[np.ndarray, np.ndarray]:
    """(P, N, 22, 3) robot-space targets and (P, N, 22) masks of task samples."""
    from services.prior.sampling.guidance import dense_hints

    pairs = [dense_hints(list(s.constraints), s.num_frames) for s in samples]
    return np.stack([h.numpy() for h, _ in pairs]), np.stack([m.numpy() for _, m in pairs])


def _sample(
    pipe: Any, text: str, rows: int, N: int, preset: Any, hint: np.ndarray, mask: np.ndarray, seed: int
) -> tuple[np.ndarray, np.ndarray]:
    """``rows`` clips of one prompt; noise from ``torch.Generator().manual_seed(seed)``."""
    import torch

    out = pipe.sample(
        [text] * rows,
        N,
        preset,
        torch.as_tensor(hint, dtype=torch.float32),
        torch.as_tensor(mask),
        torch.Generator().manual_seed(seed),
    )
    return out.features.double().numpy(), out.keypoints.double().numpy()


def _calibrate(
    pipe: Any,
    samples: Sequence[Any],
    hint: np.ndarray,
    mask: np.ndarray,
    scales: Sequence[float],
    retarget_scale: float,
    cfg: CalibConfig,
) -> _Method:
    """Prompt calibration: every scale per prompt, retarget, keep the closest in robot space."""
    from services.prior.sampling.guidance import PRESETS

    t0 = time.perf_counter()
    S, P = len(scales), len(samples)
    f = np.asarray(scales)[:, None, None, None]
    human = []
    for p, s in enumerate(samples):
        _, kp = _sample(
            pipe,
            s.text,
            S,
            s.num_frames,
            PRESETS[cfg.preset],
            hint[p][None] * f,
            np.repeat(mask[p][None], S, 0),
            cfg.seed + p,
        )
        human.append(kp)
    trajs = retarget_human(
        np.concatenate(human),
        retarget_scale,
        [s.text for s in samples for _ in scales],
        cfg.batch_size,
        cfg.retarget_iterations,
    )
    kept, errs, rows = [], [], []
    for p in range(P):
        cand = trajs[p * S : (p + 1) * S]
        e = [control_l2(robot_keypoints(t), hint[p], mask[p]) for t in cand]
        best = int(np.argmin(e))
        kept.append(cand[best])
        errs.append(e[best])
        rows.append({"control_l2_m_per_scale": e, "best_scale": float(scales[best])})
    return _Method(kept, errs, P * S, time.perf_counter() - t0, rows)


def _robot(
    pipe: Any, samples: Sequence[Any], hint: np.ndarray, mask: np.ndarray, cfg: CalibConfig
) -> tuple[_Method, _Method]:
    """Pre-retargeting: the robot-space prior prompted directly, then F_post.

    Draws ``cfg.robot_best_of`` candidates per prompt (one batch from seed + p) and returns two
    methods: candidate 0 of every prompt, and the candidate closest to the constraints.
    """
    from services.prior.sampling.guidance import PRESETS
    from services.prior.sampling.postprocess import PostConfig, features_to_trajectories

    t0 = time.perf_counter()
    k = cfg.robot_best_of
    post = PostConfig(batch_size=cfg.batch_size)
    if cfg.f_post_iterations is not None:
        post = replace(post, options=replace(post.options, iterations=cfg.f_post_iterations))
    feats, kps = [], []
    for p, s in enumerate(samples):
        fe, kp = _sample(
            pipe,
            s.text,
            k,
            s.num_frames,
            PRESETS[cfg.preset],
            np.repeat(hint[p][None], k, 0),
            np.repeat(mask[p][None], k, 0),
            cfg.seed + p,
        )
        feats.append(fe)
        kps.append(kp)
    trajs, _ = features_to_trajectories(
        np.concatenate(feats),
        np.concatenate(kps),
        [s.text for s in samples for _ in range(k)],
        post,
        np.stack([s.hand_state for s in samples for _ in range(k)]),
    )
    elapsed = time.perf_counter() - t0
    first, best = _Method([], [], len(samples), elapsed, []), _Method([], [], len(samples) * k, elapsed, [])
    for p in range(len(samples)):
        cand = trajs[p * k : (p + 1) * k]
        e = [control_l2(robot_keypoints(t), hint[p], mask[p]) for t in cand]
        j = int(np.argmin(e))
        first.trajectories.append(cand[0])
        first.control_l2.append(e[0])
        first.per_prompt.append({})
        best.trajectories.append(cand[j])
        best.control_l2.append(e[j])
        best.per_prompt.append({"control_l2_m_per_candidate": e, "best_candidate": j})
    return first, best


def _metrics(
    method: _Method,
    samples: Sequence[Any],
    hint: np.ndarray,
    mask: np.ndarray,
    evaluator: Any,
    reference: np.ndarray,
    cfg: CalibConfig,
) -> dict[str, Any]:
    """Screen the kept trajectories and compute the method's row (module doc)."""
    from services.common.motion_features import encode_trajectory
    from services.prior.evaluation.embedding import frechet_distance
    from services.prior.tasks.post_optimize import PostOptConfig
    from services.prior.tasks.screening import screen

    t0 = time.perf_counter()
    post = PostOptConfig()
    if cfg.post_opt_iterations is not None:
        post = replace(post, iterations=cfg.post_opt_iterations)
    screened = screen(method.trajectories, samples, post)
    screen_s = time.perf_counter() - t0
    emb_x = evaluator.embed_motions([encode_trajectory(t).features for t in method.trajectories])
    valid = [c.kept for c in screened]
    n_valid = int(sum(valid))
    counts: dict[str, int] = {}
    values: dict[str, list[float]] = {}
    for c in screened:
        for v in (*c.pre_verdicts, *c.verdicts):
            counts[v.name] = counts.get(v.name, 0) + int(v.passed)
            if v.value is not None:
                values.setdefault(v.name, []).append(float(v.value))
    after = [
        control_l2(robot_keypoints(c.trajectory), hint[p], mask[p]) if c.post is not None else None
        for p, c in enumerate(screened)
    ]
    for p, c in enumerate(screened):
        method.per_prompt[p] |= {
            "control_l2_m": method.control_l2[p],
            "control_l2_after_post_m": after[p],
            "valid": bool(c.kept),
            "failed": [v.name for v in (*c.pre_verdicts, *c.verdicts) if not v.passed],
        }
    post_vals = [a for a in after if a is not None]
    return {
        "fid": frechet_distance(reference, emb_x) if len(emb_x) >= 2 and len(reference) >= 2 else None,
        "control_l2_m": float(np.mean(method.control_l2)),
        "control_l2_after_post_m": float(np.mean(post_vals)) if post_vals else None,
        "valid_pct": 100.0 * n_valid / len(screened),
        "valid": n_valid,
        "prompts": len(screened),
        "samples_drawn": method.drawn,
        "samples_per_valid": method.drawn / n_valid if n_valid else None,
        "filter_pass": {k: v / len(screened) for k, v in counts.items()},
        "filter_median": {k: float(np.median(v)) for k, v in values.items()},
        "wall_s": method.generate_s + screen_s,
        "generate_s": method.generate_s,
        "screen_s": screen_s,
    }
