"""Evaluation: success ratio and control error over randomised environments.

As in the paper's Table "Task-wise Performance" (100 randomised environments per task): every
environment plays one episode from the start of a reference clip (no adaptive phases) with
domain randomisation on, driven by the exported TorchScript policy (the deterministic mean
action, exactly what the gateway runs). Control error: the smallest distance between the
intended and the actual interaction point within the task window (``TaskConfig.control_error``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from protos.errors import InvalidInput
from protos.policy import METADATA_FILES, PolicyMetadata
from services.trainer.env import EnvConfig, G1TrackingEnv, policy_observation_terms
from services.trainer.references import ReferenceBank
from services.trainer.tasks.base import TaskConfig

__all__ = ["EvalResult", "evaluate_policy", "format_table"]


@dataclass(frozen=True)
class EvalResult:
    """One task's evaluation.

    Attributes:
        task: Task name.
        episodes: Environments evaluated (one episode each).
        success_ratio: Fraction of episodes that achieved the task.
        control_error_m: Mean control error over episodes that reached the task window, m (None: none did).
        terminated_ratio: Fraction of episodes ended early (fall / tracking loss).
        seed: Random seed of the randomisation.
    """

    task: str
    episodes: int
    success_ratio: float
    control_error_m: float | None
    terminated_ratio: float
    seed: int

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
) -> EvalResult:
    """Run one randomised episode per env with the TorchScript policy of ``policy_dir``.

    Raises:
        InvalidInput: No TorchScript policy there, or its observation layout is not the env's.
    """
    meta_path = policy_dir / METADATA_FILES["torchscript"]
    meta = PolicyMetadata.load(meta_path)
    if [t.model_dump() for t in meta.observation] != [t.model_dump() for t in policy_observation_terms()]:
        raise InvalidInput("policy", f"{meta_path}: observation layout differs from the trainer env's")
    if num_envs <= 0:
        raise InvalidInput("num_envs", f"must be > 0, got {num_envs}")
    module = torch.jit.load(str(policy_dir / meta.policy_file), map_location="cpu").eval()
    cfg = replace(env_cfg or EnvConfig(), adaptive_sampling=False, randomize=True)
    env = G1TrackingEnv(task, bank, num_envs, cfg, seed=seed)
    try:
        obs = env.get_observations()
        limit = env.max_episode_length + 1
        for _ in range(limit):
            with torch.no_grad():
                action = module(obs["policy"])
            obs, _, _, _ = env.step(action)
            if (env.episodes_done > 0).all():
                break
        out = env.first_outcome.copy()
        open_ = np.isnan(out[:, 0])  # still running at the limit: take the episode so far
        out[open_, 0], out[open_, 1], out[open_, 2] = env.success[open_], env.min_error[open_], 0.0
    finally:
        env.close()
    success = np.nan_to_num(out[:, 0], nan=0.0)
    errors = out[:, 1][np.isfinite(out[:, 1])]
    return EvalResult(
        task=task.name,
        episodes=num_envs,
        success_ratio=float(success.mean()),
        control_error_m=float(errors.mean()) if errors.size else None,
        terminated_ratio=float(np.nan_to_num(out[:, 2], nan=0.0).mean()),
        seed=seed,
    )


def format_table(results: list[EvalResult]) -> str:
    """The paper's Task-wise Performance table (Markdown)."""
    lines = ["| Task | Success Ratio ↑ | Control Error (m) ↓ | Episodes |", "|---|---|---|---|"]
    for r in results:
        err = (
            "–"
            if r.control_error_m is None or not math.isfinite(r.control_error_m)
            else f"{r.control_error_m:.3f}"
        )
        lines.append(f"| {r.task} | {r.success_ratio:.2f} | {err} | {r.episodes} |")
    return "\n".join(lines)
