"""PPO training of a task on a reference batch with rsl-rl's ``OnPolicyRunner``; resumable.

Under ``torchrun`` (``WORLD_SIZE`` > 1) the run is data parallel through rsl-rl's distributed mode:
every rank steps its own env shard (``num_envs`` each, its own seed), PPO all-reduces the gradients
and the KL, and rank 0 alone writes checkpoints, TensorBoard and ``progress.jsonl`` (counts summed
over the ranks). rsl-rl's own set-up is NCCL on ``cuda:LOCAL_RANK`` only; :func:`runner_class`
adds gloo on the CPU, which is how it is tested (two CPU processes).

A run directory holds rsl-rl's checkpoints ``model_<it>.pt`` (state dicts only; read back with
``torch.load(weights_only=True)``), its TensorBoard events, ``progress.jsonl`` (one line per
iteration: env steps, mean reward, success ratio, control error) and, at the end, the exported
policy in ``policy/`` (``services.trainer.export``). Calling :func:`train` again on the same
directory resumes from the newest checkpoint.
"""

from __future__ import annotations

import logging
import os
import re
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from protos.errors import InvalidInput
from services.trainer.config import progress_log
from services.trainer.env import EnvConfig, G1TrackingEnv
from services.trainer.references import ReferenceBank
from services.trainer.tasks.base import TaskConfig

__all__ = [
    "ActorCriticConfig",
    "PPOConfig",
    "Progress",
    "RunnerConfig",
    "TrainCancelled",
    "latest_checkpoint",
    "rank_and_world",
    "runner_class",
    "train",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class PPOConfig:
    """rsl-rl ``PPO`` arguments (BeyondMimic / mjlab G1 tracking values)."""

    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    clip_param: float = 0.2
    gamma: float = 0.99
    lam: float = 0.95
    value_loss_coef: float = 1.0
    entropy_coef: float = 0.005
    learning_rate: float = 1e-3
    max_grad_norm: float = 1.0
    use_clipped_value_loss: bool = True
    schedule: str = "adaptive"
    desired_kl: float = 0.01


@dataclass(frozen=True, kw_only=True)
class ActorCriticConfig:
    """The actor and critic MLPs (``rsl_rl.models.MLPModel``)."""

    actor_hidden_dims: tuple[int, ...] = (512, 256, 128)
    critic_hidden_dims: tuple[int, ...] = (512, 256, 128)
    activation: str = "elu"
    init_noise_std: float = 0.5
    """Initial action std. mjlab uses 1.0 with thousands of GPU environments; measured here (Punch,
    128 envs): at 1.0 the random policy's action-rate cost (−0.11 per step) outweighs all tracking
    terms together (+0.06) and every episode falls within 0.6 s, so a CPU budget starts at 0.5."""
    obs_normalization: bool = True


@dataclass(frozen=True, kw_only=True)
class RunnerConfig:
    """``OnPolicyRunner`` settings."""

    num_steps_per_env: int = 24
    save_interval: int = 50
    seed: int = 0
    ppo: PPOConfig = field(default_factory=PPOConfig)
    model: ActorCriticConfig = field(default_factory=ActorCriticConfig)

    def to_rsl_rl(self) -> dict[str, Any]:
        """The train_cfg dict ``OnPolicyRunner`` takes."""
        m = self.model

        def net(dims: tuple[int, ...], dist: bool) -> dict[str, Any]:
            cfg: dict[str, Any] = {
                "class_name": "MLPModel",
                "hidden_dims": list(dims),
                "activation": m.activation,
                "obs_normalization": m.obs_normalization,
            }
            if dist:
                cfg["distribution_cfg"] = {"class_name": "GaussianDistribution", "init_std": m.init_noise_std}
            return cfg

        return {
            "num_steps_per_env": self.num_steps_per_env,
            "save_interval": self.save_interval,
            "seed": self.seed,
            "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
            "algorithm": {"class_name": "PPO", **asdict(self.ppo)},
            "actor": net(m.actor_hidden_dims, True),
            "critic": net(m.critic_hidden_dims, False),
            "logger": "tensorboard",
        }


@dataclass(frozen=True)
class Progress:
    """One iteration's summary (a ``progress.jsonl`` line).

    Attributes:
        iteration: rsl-rl iteration index (0-based, continues across resumes).
        env_steps: Environment steps so far in this process's run plus the resumed ones.
        mean_reward: Mean per-step reward of the iteration's rollouts.
        episodes: Episodes finished in the iteration.
        success_ratio: Successes / eligible episodes, the paper's criterion (None without an eligible one).
        control_error_m: Mean control error of eligible episodes, m (None without one).
        iteration_s: Wall-clock of the iteration, s.
        strict_success_ratio: Strict successes / eligible episodes (None without an eligible one).
        terminated_ratio: Episodes that ended early / episodes (None without an episode).
        mean_episode_s: Mean length of the finished episodes, s (None without one).
    """

    iteration: int
    env_steps: int
    mean_reward: float
    episodes: int
    success_ratio: float | None
    control_error_m: float | None
    iteration_s: float
    strict_success_ratio: float | None = None
    terminated_ratio: float | None = None
    mean_episode_s: float | None = None


class TrainCancelled(Exception):
    """Raised by a progress callback to stop training (the checkpoint of the iteration is kept)."""


class _TimeUp(Exception):
    """The run's wall-clock budget is spent (internal: :func:`train` saves and returns)."""


_RANK_SEED_STRIDE = 1_000_003
"""Env seed offset between the ranks of a distributed run (each rank its own episodes)."""


def rank_and_world() -> tuple[int, int]:
    """``(RANK, WORLD_SIZE)`` of this process as ``torchrun`` sets them; ``(0, 1)`` alone."""
    return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))


def runner_class() -> type:
    """rsl-rl's ``OnPolicyRunner`` whose distributed mode also runs on the CPU.

    rsl-rl (5.5) sets distributed training up only as NCCL with each rank on ``cuda:LOCAL_RANK``;
    its PPO then broadcasts the parameters, all-reduces gradients and KL with plain
    ``torch.distributed`` calls, which gloo supports. On a CPU device this runner opens (or joins)
    a gloo process group instead and hands PPO the same ``multi_gpu`` config; on CUDA it is
    rsl-rl's own set-up.
    """
    from rsl_rl.runners import OnPolicyRunner

    class Runner(OnPolicyRunner):
        def _configure_multi_gpu(self) -> None:
            world = int(os.getenv("WORLD_SIZE", "1"))
            if world <= 1 or str(self.device).startswith("cuda"):
                super()._configure_multi_gpu()
                return
            import torch.distributed as dist

            if not dist.is_initialized():
                dist.init_process_group("gloo")
            self.gpu_world_size = dist.get_world_size()
            self.gpu_global_rank = dist.get_rank()
            self.gpu_local_rank = int(os.getenv("LOCAL_RANK", "0"))
            self.is_distributed = True
            self.cfg["multi_gpu"] = {
                "global_rank": self.gpu_global_rank,
                "local_rank": self.gpu_local_rank,
                "world_size": self.gpu_world_size,
            }

    return Runner


def _all_sum(values: list[float], world: int) -> list[float]:
    """``values`` summed over the ranks (unchanged alone)."""
    if world <= 1:
        return values
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return [float(x) for x in t]


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The newest ``model_<it>.pt`` in ``run_dir`` (None when there is none)."""
    best: tuple[int, Path] | None = None
    for p in run_dir.glob("model_*.pt"):
        m = re.fullmatch(r"model_(\d+)\.pt", p.name)
        if m and (best is None or int(m.group(1)) > best[0]):
            best = (int(m.group(1)), p)
    return None if best is None else best[1]


def train(
    task: TaskConfig,
    bank: ReferenceBank,
    run_dir: Path,
    iterations: int,
    num_envs: int,
    env_cfg: EnvConfig | None = None,
    runner_cfg: RunnerConfig | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    time_limit_s: float | None = None,
) -> Any:
    """Train (or resume) until ``iterations`` iterations are done; returns the ``OnPolicyRunner``.

    Args:
        task: Task config.
        bank: Reference batch.
        run_dir: Run directory (checkpoints, TensorBoard, progress.jsonl); resumed if it has a checkpoint.
        iterations: Total iterations of the run (> 0); a resumed run does only the rest.
        num_envs: Parallel environments (> 0).
        env_cfg: Simulation settings (its ``device`` is the runner's too).
        runner_cfg: PPO / runner settings.
        on_progress: Called after every iteration (on rank 0 under torchrun); may raise
            :class:`TrainCancelled` (every rank then stops at that iteration).
        time_limit_s: Wall-clock budget of this call, s: after the iteration that exceeds it the
            run saves a checkpoint and returns as if done (resume it with more ``iterations``).

    Raises:
        InvalidInput: Non-positive ``iterations`` or ``num_envs``.
    """
    if iterations <= 0:
        raise InvalidInput("iterations", f"must be > 0, got {iterations}")
    if num_envs <= 0:
        raise InvalidInput("num_envs", f"must be > 0, got {num_envs}")
    runner_cfg = runner_cfg or RunnerConfig()
    rank, world = rank_and_world()
    env_cfg = env_cfg or EnvConfig()
    if world > 1 and env_cfg.device.startswith("cuda"):  # each rank on its own GPU
        env_cfg = replace(env_cfg, device=f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}")
    torch.manual_seed(runner_cfg.seed)
    run_dir.mkdir(parents=True, exist_ok=True)
    env = G1TrackingEnv(task, bank, num_envs, env_cfg, seed=runner_cfg.seed + _RANK_SEED_STRIDE * rank)
    log_dir = str(run_dir) if rank == 0 else None
    runner = runner_class()(env, runner_cfg.to_rsl_rl(), log_dir=log_dir, device=env.device)
    resumed_steps = 0
    ckpt = latest_checkpoint(run_dir)
    if ckpt is not None:
        saved = torch.load(ckpt, weights_only=True, map_location=env.device)
        runner.alg.load(saved, None, strict=True)
        runner.current_learning_iteration = int(saved["iter"]) + 1
        if rank == 0:
            kept = progress_log(run_dir).keep_until(runner.current_learning_iteration - 1)
            resumed_steps = int(kept[-1]["env_steps"]) if kept else 0
        logger.info("resumed %s at iteration %d", ckpt, runner.current_learning_iteration)
    env.curriculum_step = runner.current_learning_iteration * runner_cfg.num_steps_per_env
    per_iteration = runner_cfg.num_steps_per_env * num_envs * world
    started = time.perf_counter()
    state = {"steps": resumed_steps, "t": started, "reward": 0.0, "n": 0}
    original_log = runner.logger.log
    original_step = runner.logger.process_env_step

    def process_env_step(rewards: torch.Tensor, dones: torch.Tensor, extras: dict, *args: Any) -> None:
        state["reward"] += float(rewards.mean())
        state["n"] += 1
        original_step(rewards, dones, extras, *args)

    keys = tuple(env.empty_stats())

    def log(**kwargs: Any) -> None:
        original_log(**kwargs)
        now = time.perf_counter()
        summed = _all_sum([env.stats[k] for k in keys] + [state["reward"], state["n"]], world)
        st = dict(zip(keys, summed[: len(keys)], strict=True))
        reward, n = summed[len(keys) :]
        state["steps"] += per_iteration
        progress = Progress(
            iteration=int(kwargs["it"]),
            env_steps=int(state["steps"]),
            mean_reward=reward / max(1.0, n),
            episodes=int(st["episodes"]),
            success_ratio=st["successes"] / st["eligible"] if st["eligible"] else None,
            control_error_m=st["error_sum"] / st["errors"] if st["errors"] else None,
            iteration_s=now - state["t"],
            strict_success_ratio=st["strict"] / st["eligible"] if st["eligible"] else None,
            terminated_ratio=st["terminated"] / st["episodes"] if st["episodes"] else None,
            mean_episode_s=st["length_s"] / st["episodes"] if st["episodes"] else None,
        )
        state.update(t=now, reward=0.0, n=0)
        env.stats = env.empty_stats()
        cancelled = False
        if rank == 0:
            progress_log(run_dir).append(asdict(progress))
            if runner.logger.writer is not None and progress.success_ratio is not None:
                runner.logger.writer.add_scalar(
                    "Task/success_vs_env_steps", progress.success_ratio, progress.env_steps
                )
            if on_progress is not None:
                try:
                    on_progress(progress)
                except TrainCancelled:
                    if world <= 1:
                        raise
                    cancelled = True
        time_up = time_limit_s is not None and now - started >= time_limit_s
        if world > 1:  # every rank stops at the same iteration (or the collectives hang)
            stop_cancel, stop_time = _all_sum([float(cancelled), float(time_up)], world)
            cancelled, time_up = stop_cancel > 0, stop_time > 0
        if cancelled:
            raise TrainCancelled(str(run_dir.name))
        if time_up:
            raise _TimeUp

    runner.logger.log = log  # type: ignore[method-assign]
    runner.logger.process_env_step = process_env_step  # type: ignore[method-assign]
    remaining = iterations - runner.current_learning_iteration
    try:
        if remaining > 0:
            runner.learn(remaining)
    except TrainCancelled:
        if runner.logger.writer is not None:
            runner.save(str(run_dir / f"model_{runner.current_learning_iteration}.pt"))
        raise
    except _TimeUp:
        if rank == 0:
            runner.save(str(run_dir / f"model_{runner.current_learning_iteration}.pt"))
        logger.info("time limit reached after iteration %d", runner.current_learning_iteration)
    finally:
        env.close()
    return runner
