"""``dreamctl trainer train|eval|worker``, ``dreamctl serve trainer`` and ``dreamctl bench trainer``.

Imports lightly: torch, MuJoCo and rsl-rl load inside the command functions.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

from protos.errors import InvalidInput
from services.cli.groups import add_serve_arguments, run_app, subgroup

__all__ = ["SERVE_PORT", "register"]

SERVE_PORT = 8104
"""Default port of ``dreamctl serve trainer``."""

logger = logging.getLogger(__name__)


def _positive(name: str, value: int) -> int:
    if value <= 0:
        raise InvalidInput(name, f"must be > 0, got {value}")
    return value


def _add_physics_arguments(p: argparse.ArgumentParser) -> None:
    """``--backend`` and ``--device`` (checked by ``EnvConfig``: an error names the field)."""
    p.add_argument(
        "--backend",
        default="mujoco",
        help="physics backend: mujoco (MuJoCo C on CPU threads, default), mjx (MuJoCo's JAX port) "
        "or warp (MuJoCo Warp)",
    )
    p.add_argument(
        "--device",
        default="cpu",
        help="cpu (default), cuda or cuda:<i>: where torch (and mjx's or warp's physics) runs",
    )


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``trainer`` command group, ``serve trainer`` and ``bench trainer``."""
    p = sub.add_parser("trainer", help="RL training of G1 skills in MuJoCo (rsl-rl PPO)")
    tsub = p.add_subparsers(dest="trainer_command", metavar="SUBCOMMAND", required=True)

    tr = tsub.add_parser("train", help="train (or resume) a task policy on a reference batch, locally")
    tr.add_argument("--task", required=True, help="task name (punch, step_punch, pick, deep_squat, ...)")
    tr.add_argument("--references", type=Path, required=True, help="directory of RobotTrajectory .npz files")
    tr.add_argument("--iterations", type=int, required=True, help="total PPO iterations of the run")
    tr.add_argument("--num-envs", type=int, default=512, help="parallel environments (default 512)")
    tr.add_argument("--out", type=Path, required=True, help="run directory (resumed if it has checkpoints)")
    tr.add_argument("--threads", type=int, default=2, help="physics threads (default 2)")
    tr.add_argument("--steps-per-env", type=int, default=24, help="rollout length per iteration (default 24)")
    tr.add_argument(
        "--save-interval", type=int, default=50, help="checkpoint every N iterations (default 50)"
    )
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument(
        "--root-cutoff-hz",
        type=float,
        default=None,
        help="low-pass of the references' root, Hz (default: the joints' 8 Hz)",
    )
    tr.add_argument(
        "--desired-kl",
        type=float,
        default=None,
        help="PPO's adaptive-learning-rate KL target (default: PPOConfig's 0.01)",
    )
    tr.add_argument(
        "--init-noise-std", type=float, default=None, help="initial action std (default: RunnerConfig's)"
    )
    tr.add_argument(
        "--time-limit-min",
        type=float,
        default=None,
        help="wall-clock budget, min: stop after the iteration that exceeds it, save and export",
    )
    tr.add_argument(
        "--mode",
        choices=("autonomous", "tracking"),
        default="autonomous",
        help="autonomous: the paper's policy, no reference input (default); tracking: the "
        "reference-conditioned residual variant (not the paper's)",
    )
    tr.add_argument(
        "--goal-focus",
        type=float,
        default=None,
        help="fraction of episodes started shortly before t_g (default: EnvConfig's; 1 = only those)",
    )
    tr.add_argument(
        "--target-clamps",
        choices=TARGET_CLAMPS,
        default="gateway",
        help="which of the gateway's joint-target clamps training applies: gateway = both, the step "
        "clamp then the soft limits (default; what the robot is sent); limits / step = only one; "
        "none = full-range, unclamped targets. Anything but gateway is an ablation: the gateway "
        "clamps every policy's targets on the robot",
    )
    tr.add_argument(
        "--push-ramp-steps",
        type=int,
        default=None,
        help="push curriculum: policy steps per env over which pushes grow from 0 to full "
        "(default: EnvConfig's; 0 = full pushes from the start)",
    )
    tr.add_argument(
        "--step-clamp-ramp",
        type=int,
        nargs=2,
        metavar=("START", "END"),
        default=None,
        help="step-clamp curriculum, policy steps per env: no step clamp before START, the "
        "gateway's from END, shrinking in between (default: the gateway's clamp from the start)",
    )
    tr.add_argument(
        "--goal-lead-s",
        type=float,
        nargs=2,
        metavar=("LO", "HI"),
        default=None,
        help="lead of a goal-focused start before t_g, s (default 0.7 2.5)",
    )
    _add_physics_arguments(tr)
    tr.set_defaults(func=_train)

    ev = tsub.add_parser("eval", help="success ratio + control error over randomised envs (JSON + table)")
    ev.add_argument("--policy", type=Path, required=True, help="exported policy directory")
    ev.add_argument("--task", required=True, help="task name")
    ev.add_argument("--references", type=Path, required=True, help="directory of RobotTrajectory .npz files")
    ev.add_argument("--num-envs", type=int, default=100, help="environments = episodes (default 100)")
    ev.add_argument("--threads", type=int, default=2)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument(
        "--root-cutoff-hz",
        type=float,
        default=None,
        help="low-pass of the references' root, Hz (default: the training run's, from the policy metadata)",
    )
    ev.add_argument("--out", type=Path, default=None, help="write the JSON result here too")
    ev.add_argument(
        "--start-lead-s",
        type=float,
        default=None,
        help="start each episode this many seconds before the clip's t_g (default: at its first frame)",
    )
    ev.add_argument("--video", type=Path, default=None, help="render env 0's episode into this .gif")
    _add_physics_arguments(ev)
    ev.set_defaults(func=_eval)

    wk = tsub.add_parser("worker", help="run training jobs from the train stream until stopped")
    wk.add_argument("--threads", type=int, default=None, help="physics threads per job (default: settings)")
    wk.set_defaults(func=_worker)

    bench = subgroup(sub, "bench", "side-by-side benchmarks against named references")
    bp = bench.add_parser("trainer", help="our env vs raw mj_step (N=1,64,512 x 1,2 threads), PPO iteration")
    bp.add_argument(
        "--envs", type=int, nargs="+", default=None, help="env counts (default 1 64 512; with mjx/warp: 64)"
    )
    bp.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    bp.add_argument("--seconds", type=float, default=2.0, help="measuring time per configuration")
    bp.add_argument(
        "--references", type=Path, default=None, help="reference clips (default: the demo G1 clip)"
    )
    _add_physics_arguments(bp)
    bp.set_defaults(func=_bench)

    serve = subgroup(sub, "serve", "run a service's HTTP API")
    sp = serve.add_parser("trainer", help="the trainer API (training jobs)")
    add_serve_arguments(sp, default_port=SERVE_PORT)
    sp.set_defaults(func=_serve)


def _bank(path: Path, root_cutoff_hz: float | None = None):  # type: ignore[no-untyped-def]
    from protos.policy import CONTROL_HZ
    from services.trainer.references import ReferenceBank, load_trajectories

    if root_cutoff_hz is not None and not root_cutoff_hz > 0:
        raise InvalidInput("root_cutoff_hz", f"must be > 0, got {root_cutoff_hz}")
    return ReferenceBank.from_trajectories(load_trajectories(path), CONTROL_HZ, root_cutoff_hz=root_cutoff_hz)


TARGET_CLAMPS = ("gateway", "limits", "step", "none")
"""``--target-clamps`` choices: which of the gateway's two target clamps the training env applies."""


def _target_clamps(choice: str) -> dict[str, Any]:
    """EnvConfig overrides for a ``--target-clamps`` choice (empty for the gateway's both)."""
    if choice not in TARGET_CLAMPS:
        raise InvalidInput("target_clamps", f"must be one of {', '.join(TARGET_CLAMPS)}, got {choice!r}")
    out: dict[str, Any] = {}
    if choice in ("step", "none"):
        out["target_limit_factor"] = 1.0
    if choice in ("limits", "none"):
        out["target_speed_factor"] = None
    return out


def _goal_sampling(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if args.goal_focus is not None:
        out["goal_focus"] = args.goal_focus
    if args.goal_lead_s is not None:
        out["goal_lead_s"] = tuple(args.goal_lead_s)
    if getattr(args, "push_ramp_steps", None) is not None:
        out["push_ramp_steps"] = args.push_ramp_steps
    if getattr(args, "step_clamp_ramp", None) is not None:
        out["step_clamp_ramp_steps"] = tuple(args.step_clamp_ramp)
    return out


def _train(args: argparse.Namespace) -> int:
    from services.trainer.tasks import make_task

    task = make_task(args.task)
    iterations = _positive("iterations", args.iterations)
    num_envs = _positive("num_envs", args.num_envs)
    bank = _bank(args.references, args.root_cutoff_hz)
    from dataclasses import replace

    import torch

    from services.trainer.env import EnvConfig
    from services.trainer.export import export_policy
    from services.trainer.train import (
        ActorCriticConfig,
        PPOConfig,
        Progress,
        RunnerConfig,
        rank_and_world,
        train,
    )

    torch.set_num_threads(1)
    env_cfg = EnvConfig(
        threads=_positive("threads", args.threads),
        mode=args.mode,
        backend=args.backend,
        device=args.device,
        **_goal_sampling(args),
        **_target_clamps(args.target_clamps),
    )
    model = ActorCriticConfig()
    if args.init_noise_std is not None:
        if not args.init_noise_std > 0:
            raise InvalidInput("init_noise_std", f"must be > 0, got {args.init_noise_std}")
        model = replace(model, init_noise_std=args.init_noise_std)
    ppo = PPOConfig()
    if args.desired_kl is not None:
        if not 0.0 < args.desired_kl <= 1.0:
            raise InvalidInput("desired_kl", f"must be in (0, 1], got {args.desired_kl}")
        ppo = replace(ppo, desired_kl=args.desired_kl)
    runner_cfg = RunnerConfig(
        num_steps_per_env=_positive("steps_per_env", args.steps_per_env),
        save_interval=_positive("save_interval", args.save_interval),
        seed=args.seed,
        model=model,
        ppo=ppo,
    )

    def report(p: Progress) -> None:
        ok = "–" if p.success_ratio is None else f"{p.success_ratio:.2f}"
        logger.info(
            "iteration %d  env steps %d  reward %.3f  success %s", p.iteration, p.env_steps, p.mean_reward, ok
        )

    if args.time_limit_min is not None and not args.time_limit_min > 0:
        raise InvalidInput("time_limit_min", f"must be > 0, got {args.time_limit_min}")
    limit = None if args.time_limit_min is None else 60.0 * args.time_limit_min
    runner = train(
        task,
        bank,
        args.out,
        iterations,
        num_envs,
        env_cfg,
        runner_cfg,
        on_progress=report,
        time_limit_s=limit,
    )
    rank, world = rank_and_world()
    if rank != 0:  # under torchrun rank 0 exports
        return 0
    meta = {
        "iterations": iterations,
        "num_envs": num_envs,
        "ranks": world,
        "references": str(args.references),
        "root_cutoff_hz": args.root_cutoff_hz,
        "target_clamps": args.target_clamps,
        "step_clamp_ramp": args.step_clamp_ramp,
    }
    paths = export_policy(
        runner.alg.get_policy(),
        task,
        env_cfg,
        bank,
        args.out / "policy",
        meta,
        reference=runner.env.export_reference(),
    )
    print(json.dumps({"run": str(args.out), "policy": {k: str(v) for k, v in paths.items()}}))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from services.trainer.tasks import make_task

    task = make_task(args.task)
    num_envs = _positive("num_envs", args.num_envs)
    if not args.policy.is_dir():
        raise InvalidInput("policy", f"{args.policy} is not a policy directory")
    root_hz = args.root_cutoff_hz
    if root_hz is None:  # the training run's, recorded in the export
        from protos.policy import METADATA_FILES, PolicyMetadata

        meta_path = args.policy / METADATA_FILES["torchscript"]
        if meta_path.is_file():
            recorded = PolicyMetadata.load(meta_path).meta.get("root_cutoff_hz")
            root_hz = None if recorded is None else float(recorded)
    bank = _bank(args.references, root_hz)
    import torch

    from services.trainer.env import EnvConfig
    from services.trainer.evaluate import evaluate_policy, format_table

    torch.set_num_threads(1)
    cfg = EnvConfig(threads=_positive("threads", args.threads), backend=args.backend, device=args.device)
    if args.video is not None and args.video.suffix.lower() != ".gif":
        raise InvalidInput("video", f"{args.video.name}: only .gif is supported")
    result = evaluate_policy(
        args.policy, task, bank, num_envs, args.seed, cfg, start_lead_s=args.start_lead_s, video=args.video
    )
    print(format_table([result]))
    line = json.dumps(result.to_json())
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(line + "\n")
    print(line)
    return 0


def _worker(args: argparse.Namespace) -> int:
    from services.trainer.worker import run_worker

    return run_worker(threads=args.threads)


def _bench(args: argparse.Namespace) -> int:
    from services.trainer.bench import bench_backend, bench_trainer
    from services.trainer.physics import check_backend

    check_backend(args.backend, args.device)
    for n in args.envs or []:
        _positive("envs", n)
    if args.backend == "mujoco" and args.device == "cpu":
        bench_trainer(args.envs or [1, 64, 512], args.threads, args.seconds, args.references)
    else:
        threads = _positive("threads", args.threads[-1])
        bench_backend(args.backend, args.device, args.envs or [64], threads, args.seconds, args.references)
    return 0


def _serve(args: argparse.Namespace) -> int:
    return run_app("services.trainer.app:create_app", args)
