"""Evaluation: success ratio and control error over randomised environments.

As in the paper's Table "Task-wise Performance" (100 randomised environments per task): every
environment plays one episode from the first frame of a reference clip (no adaptive phases)
through the clip's end and the hold after it, with domain randomisation on, driven by the
exported TorchScript policy (the deterministic mean action, exactly what the gateway runs).
Success is the paper's criterion (``TaskConfig.success``); the strict one
(``TaskConfig.success_strict``, e.g. Punch within 5 cm) is reported beside it. Control error: the
smallest distance between the intended and the actual interaction point within the task window
(``TaskConfig.control_error``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from protos.embodiment import JOINT_NAMES
from protos.errors import InvalidInput
from protos.policy import CONTROL_HZ, METADATA_FILES, PolicyMetadata
from services.common.render import render_gif
from services.trainer.env import EnvConfig, G1TrackingEnv, PolicyMode, policy_observation_terms
from services.trainer.references import ReferenceBank
from services.trainer.tasks.base import TaskConfig

__all__ = ["EvalResult", "evaluate_policy", "format_table"]


@dataclass(frozen=True)
class EvalResult:
    """One task's evaluation.

    Attributes:
        task: Task name.
        episodes: Environments evaluated (one episode each).
        success_ratio: Fraction of episodes that achieved the task (the paper's criterion).
        control_error_m: Mean control error over episodes that reached the task window, m (None: none did).
        terminated_ratio: Fraction of episodes ended early (fall / tracking loss).
        seed: Random seed of the randomisation.
        start_lead_s: Episodes started this long before t_g (None: at the clip's first frame).
        strict_success_ratio: Fraction that achieved the strict criterion.
        upright_ratio: Fraction that ran to the end of the clip and the hold without a termination.
        mode: The policy's mode (``autonomous`` or ``tracking``).
        clamped_share: Per joint (``protos.embodiment.JOINT_NAMES``), the share of the episodes'
            policy steps on which the gateway's clamps cut its target; joints cut on ≥ 1 % of the
            steps, most cut first (a policy that leans on a limit-pinned target shows here).
        terminations: Per termination term (``TaskConfig.terminations`` and ``non_finite``), the
            share of episodes it ended (an episode can hit more than one at its last step).
        fall_phase: Where in the skill the terminated episodes ended, as shares of all episodes
            (they sum to ``terminated_ratio``): ``before_goal`` (before t_g's window),
            ``goal_window`` (within ``window_s`` of t_g), ``after_goal`` (after the window, before
            the clip's last frame), ``hold`` (the hold after it); a task without t_g has only
            ``clip`` and ``hold``.
    """

    task: str
    episodes: int
    success_ratio: float
    control_error_m: float | None
    terminated_ratio: float
    seed: int
    start_lead_s: float | None = None
    strict_success_ratio: float | None = None
    upright_ratio: float | None = None
    mode: str = "autonomous"
    clamped_share: dict[str, float] | None = None
    terminations: dict[str, float] | None = None
    fall_phase: dict[str, float] | None = None

    def to_json(self) -> dict[str, object]:
        """JSON-ready dict."""
        return asdict(self)


def evaluate_policy(
    policy_dir: Path,
    task: TaskConfig,
    bank: ReferenceBank,
    num_envs: int = 100,
    seed: int = 0,
    env_cfg: EnvConfig | None = None,
    start_lead_s: float | None = None,
    video: Path | None = None,
) -> EvalResult:
    """Run one randomised episode per env with the TorchScript policy of ``policy_dir``.

    Args:
        policy_dir: Exported policy directory (its TorchScript file is run).
        task: Task config.
        bank: Reference clips.
        num_envs: Environments, one episode each.
        seed: Randomisation seed.
        env_cfg: Simulation settings (sampling and randomisation are set here).
        start_lead_s: Start every episode this long before its clip's t_g instead of at the
            clip's first frame (tasks with an interaction time).
        video: Also render environment 0's episode into this ``.gif`` (25 fps).

    Raises:
        InvalidInput: No TorchScript policy there, its observation layout is not the env's, or
            ``start_lead_s`` for a task without an interaction time.
    """
    meta_path = policy_dir / METADATA_FILES["torchscript"]
    meta = PolicyMetadata.load(meta_path)
    mode: PolicyMode = "autonomous" if meta.autonomous else "tracking"
    expected = policy_observation_terms(task, mode)
    if [t.model_dump() for t in meta.observation] != [t.model_dump() for t in expected]:
        raise InvalidInput("policy", f"{meta_path}: observation layout differs from the trainer env's")
    if num_envs <= 0:
        raise InvalidInput("num_envs", f"must be > 0, got {num_envs}")
    if start_lead_s is not None and (task.name == "none" or start_lead_s <= 0.0):
        raise InvalidInput(
            "start_lead_s", f"needs a task with an interaction time and a value > 0 ({task.name})"
        )
    cfg = replace(
        env_cfg or EnvConfig(),
        adaptive_sampling=False,
        randomize=True,
        mode=mode,
        push_ramp_steps=0,
        step_clamp_ramp_steps=None,
    )
    module = torch.jit.load(str(policy_dir / meta.policy_file), map_location=cfg.device).eval()
    if start_lead_s is not None:
        cfg = replace(cfg, adaptive_sampling=True, goal_focus=1.0, goal_lead_s=(start_lead_s, start_lead_s))
    env = G1TrackingEnv(task, bank, num_envs, cfg, seed=seed)
    frames: list[np.ndarray] = []
    mocap: list[tuple[np.ndarray, np.ndarray]] = []
    try:
        obs = env.get_observations()
        limit = env.max_episode_length + 1
        clamped, live_steps = np.zeros(env.target_excess.shape[1]), 0
        hits: dict[str, int] = {}
        phases = dict.fromkeys(_PHASES if task.name != "none" else ("clip", "hold"), 0)
        for step in range(limit):
            if video is not None and env.episodes_done[0] == 0 and step % 2 == 0:
                frames.append(env.qpos(0))
                mocap.append(env.mocap(0))
            with torch.no_grad():
                action = module(obs["policy"])
            live = env.episodes_done == 0  # still in the first episode: the one scored
            frame, goal, clip_end = env.frame + 1, env.goal_frame.copy(), env.bank.clip_len[env.clip] - 1
            obs, _, _, _ = env.step(action)
            clamped += (np.abs(env.target_excess[live]) > 1e-9).sum(0)
            live_steps += int(live.sum())
            fell = live & (env.episodes_done > 0) & (env.first_outcome[:, 2] == 1.0)
            for name, hit in env.termination_hits.items():
                hits[name] = hits.get(name, 0) + int((hit & fell).sum())
            for i in np.flatnonzero(fell):  # the frame the episode ended on, before its reset
                phases[_phase(int(frame[i]), int(goal[i]), int(clip_end[i]), task, env.hz)] += 1
            if (env.episodes_done > 0).all():
                break
        out = env.first_outcome.copy()
        open_ = np.isnan(out[:, 0])  # still running at the limit: take the episode so far
        out[open_, 0], out[open_, 1], out[open_, 2] = env.success[open_], env.min_error[open_], 0.0
        out[open_, 3] = env.success_strict[open_]
        if video is not None:
            render_gif(env.scene.model, frames, video, fps=env.hz / 2, mocap=mocap)
    finally:
        env.close()
    success = np.nan_to_num(out[:, 0], nan=0.0)
    errors = out[:, 1][np.isfinite(out[:, 1])]
    terminated = np.nan_to_num(out[:, 2], nan=0.0)
    return EvalResult(
        task=task.name,
        episodes=num_envs,
        success_ratio=float(success.mean()),
        control_error_m=float(errors.mean()) if errors.size else None,
        terminated_ratio=float(terminated.mean()),
        seed=seed,
        start_lead_s=start_lead_s,
        strict_success_ratio=float(np.nan_to_num(out[:, 3], nan=0.0).mean()),
        upright_ratio=float(1.0 - terminated.mean()),
        mode=mode,
        clamped_share=_clamped_share(clamped, live_steps),
        terminations={k: v / num_envs for k, v in hits.items()},
        fall_phase={k: v / num_envs for k, v in phases.items()},
    )


_PHASES = ("before_goal", "goal_window", "after_goal", "hold")
"""``EvalResult.fall_phase`` keys of a task with an interaction time, in skill order."""


def _phase(frame: int, goal_frame: int, clip_end: int, task: TaskConfig, hz: float = CONTROL_HZ) -> str:
    """Which phase of the skill reference frame ``frame`` lies in (``EvalResult.fall_phase``)."""
    if frame > clip_end:
        return "hold"
    if task.name == "none":
        return "clip"
    half = round(task.window_s * hz)
    if frame < goal_frame - half:
        return "before_goal"
    return "goal_window" if frame <= goal_frame + half else "after_goal"


def _clamped_share(counts: np.ndarray, steps: int, floor: float = 0.01) -> dict[str, float]:
    """Joint name → share of ``steps`` its target was clamped, for shares ≥ ``floor``, largest first."""
    if steps <= 0:
        return {}
    share = counts / steps
    order = np.argsort(-share, kind="stable")
    return {JOINT_NAMES[j]: round(float(share[j]), 4) for j in order if share[j] >= floor}


def format_table(results: list[EvalResult]) -> str:
    """The paper's Task-wise Performance table (Markdown)."""
    lines = [
        "| Task | Success Ratio ↑ | Strict Success ↑ | Control Error (m) ↓ | Terminated early | Episodes |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        err = (
            "–"
            if r.control_error_m is None or not math.isfinite(r.control_error_m)
            else f"{r.control_error_m:.3f}"
        )
        strict = "–" if r.strict_success_ratio is None else f"{r.strict_success_ratio:.2f}"
        cells = [r.task, f"{r.success_ratio:.2f}", strict, err, f"{r.terminated_ratio:.2f}", str(r.episodes)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
