"""``dreamctl prior …``: train, sample and evaluate the robot-space prior (imports stay light)."""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path
from typing import TYPE_CHECKING

from protos.errors import InvalidInput

if TYPE_CHECKING:  # pragma: no cover
    from protos.api_prior import SampleRequest
    from services.prior.sampling.serving import BatchOutcome

__all__ = ["parse_constraint", "register"]

_CONSTRAINT = re.compile(r"^(?P<kp>[a-z0-9_]+):(?P<a>-?\d+)(?:-(?P<b>-?\d+))?:(?P<xyz>[^:]+)$")


def parse_constraint(text: str, index: int = 0) -> tuple[str, tuple[int, ...], tuple[float, float, float]]:
    """``KEYPOINT:FRAME[-FRAME]:X,Y,Z`` → (keypoint, frames, xyz); start frame, 20 fps frame indices."""
    field = f"--constraint[{index}]"
    m = _CONSTRAINT.match(text.strip())
    if not m:
        raise InvalidInput(field, f"expected KEYPOINT:FRAME[-FRAME]:X,Y,Z, got {text!r}")
    a = int(m["a"])
    b = int(m["b"]) if m["b"] is not None else a
    if b < a:
        raise InvalidInput(field, f"frame range {a}-{b} is empty")
    try:
        xyz = tuple(float(v) for v in m["xyz"].split(","))
    except ValueError:
        raise InvalidInput(field, f"X,Y,Z must be numbers, got {m['xyz']!r}") from None
    if len(xyz) != 3 or not all(math.isfinite(v) for v in xyz):
        raise InvalidInput(field, f"X,Y,Z must be three finite numbers, got {m['xyz']!r}")
    return m["kp"], tuple(range(a, b + 1)), (xyz[0], xyz[1], xyz[2])


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``prior`` command group."""
    p = sub.add_parser("prior", help="robot-space motion prior: train, sample, evaluate")
    ps = p.add_subparsers(dest="prior_command", metavar="SUBCOMMAND", required=True)

    t = ps.add_parser("train", help="train (or resume) a prior on robot-space datasets")
    t.add_argument(
        "--dataset",
        action="append",
        required=True,
        metavar="DIR[=WEIGHT]",
        help="dataset directory with an optional mixture weight (repeatable)",
    )
    t.add_argument("--preset", default="demo", help="training preset: demo, paper, tiny (default demo)")
    t.add_argument("--out", type=Path, required=True, help="checkpoint directory (resumed if present)")
    t.add_argument("--steps", type=int, help="override the preset's steps")
    t.add_argument("--batch-size", type=int, help="override the batch size")
    t.add_argument("--lr", type=float, help="override the learning rate")
    t.add_argument("--init-from", type=Path, help="MDM checkpoint (.pt) to initialise the base branch")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, help="torch threads (default: torch's choice)")
    _device_arguments(t)
    t.add_argument("--no-resume", action="store_true", help="start over even if --out has a checkpoint")
    t.set_defaults(func=_train)

    s = ps.add_parser("sample", help="sample trajectories with text + spatio-temporal constraints")
    s.add_argument("--checkpoint", type=Path, required=True)
    s.add_argument("--text", required=True)
    s.add_argument(
        "--constraint",
        action="append",
        default=[],
        metavar="KEYPOINT:FRAME[-FRAME]:X,Y,Z",
        help="start-frame target of a keypoint at 20 fps frame(s) (repeatable)",
    )
    s.add_argument("--length-s", type=float, default=10.0, help="clip length, s (≤ 10)")
    s.add_argument("--num-samples", type=int, default=4, help="samples wanted (≤ 16)")
    s.add_argument(
        "--max-draws", type=int, help="draw up to this many so that --num-samples pass the filters"
    )
    s.add_argument(
        "--filter", action="append", default=[], metavar="NAME", help="extra filter by name (repeatable)"
    )
    s.add_argument(
        "--no-default-filters",
        action="store_true",
        help="skip the default grounded and joint_limits filters (e.g. for a jump)",
    )
    s.add_argument("--preset", default="fast", help="guidance preset: fast (default) or omnicontrol")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", type=Path, required=True, help="directory for sample_XX.npz + samples.json")
    _device_arguments(s)
    s.set_defaults(func=_sample)
    _add_eval(ps)
    _add_baseline(ps)
    _add_bench(sub)
    _add_server(sub, ps)


def _add_server(sub: argparse._SubParsersAction, ps: argparse._SubParsersAction) -> None:
    """``serve prior``, ``prior worker``, ``prior train-worker``, ``bench prior-server`` (docs/prior.md)."""
    from services.cli.groups import add_serve_arguments, subgroup

    serve = subgroup(sub, "serve", "run a service's HTTP API")
    p = serve.add_parser("prior", help="the prior server: sampling, task templates, reference batches")
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="PATH|ID",
        help="checkpoint directory or id under $DREAMCTL_HOME/checkpoints (repeatable; first = default)",
    )
    p.add_argument("--threads", type=int, help="torch threads")
    _device_arguments(p)
    add_serve_arguments(p, default_port=8102)
    p.set_defaults(func=_serve)

    for name, what, func in (
        ("worker", "reference-batch jobs from the prior-batch stream", _worker),
        ("train-worker", "prior trainings from the prior-train stream (POST /v1/trainings)", _train_worker),
    ):
        w = ps.add_parser(name, help=f"run {what}")
        w.add_argument("--threads", type=int, help="torch threads")
        _device_arguments(w)
        w.add_argument("--max-jobs", type=int, help="exit after this many jobs (default: until SIGTERM)")
        w.set_defaults(func=func)

    bench = subgroup(sub, "bench", "side-by-side benchmarks against named references")
    b = bench.add_parser(
        "prior-server", help="served /v1/samples under concurrency vs offline batched sampling"
    )
    b.add_argument("--checkpoint", required=True, metavar="PATH|ID")
    b.add_argument("--clients", type=int, default=16)
    b.add_argument("--requests", type=int, default=20, help="requests per client")
    b.add_argument("--samples", type=int, default=4, help="samples per request")
    b.add_argument("--length-s", type=float, default=6.0)
    b.add_argument("--guidance", default="fast")
    b.add_argument(
        "--trajectories", action="store_true", help="ask for trajectories too (F_post in both arms)"
    )
    b.add_argument("--threads", type=int, help="torch threads of the server and the offline arm")
    b.add_argument("--port", type=int, default=0, help="server port (0: a free one)")
    b.set_defaults(func=_bench_server)
    from services.prior.evaluation.bench_device import add_arguments as device_bench_arguments

    d = bench.add_parser("prior-device", help="prior training steps/s and fast-preset s/sample, GPU vs CPU")
    device_bench_arguments(d)
    d.set_defaults(func=_bench_device)


def _device_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", help="torch device: cpu (default), cuda, cuda:N (DREAMCTL_PRIOR_DEVICE)")
    p.add_argument(
        "--mixed-precision",
        action="store_true",
        default=None,
        help="bf16 autocast for the transformer (DREAMCTL_PRIOR_MIXED_PRECISION)",
    )


def _device_of(args: argparse.Namespace) -> tuple[str, bool]:
    """``--device`` / ``--mixed-precision``, else the settings', checked (``InvalidInput --device``)."""
    from services.common.devices import torch_device
    from services.common.settings import load_settings
    from services.prior.config import PriorSettings

    settings = load_settings(PriorSettings)
    device = args.device or settings.device
    torch_device(device, "--device")
    amp = settings.mixed_precision if args.mixed_precision is None else bool(args.mixed_precision)
    return device, amp


def _settings_with(args: argparse.Namespace, **fields: object) -> object:
    from services.common.settings import load_settings
    from services.prior.config import PriorSettings

    extra = {k: v for k, v in fields.items() if v not in (None, [])}
    return PriorSettings(**extra) if extra else load_settings(PriorSettings)  # type: ignore[arg-type]


def _serve(args: argparse.Namespace) -> int:
    from services.cli.groups import run_app

    device, amp = _device_of(args)
    settings = _settings_with(
        args, checkpoints=args.checkpoint, torch_threads=args.threads, device=device, mixed_precision=amp
    )
    return run_app("services.prior.api.app:create_app", args, settings=settings)


def _worker(args: argparse.Namespace) -> int:
    from services.prior.batches.worker import run_worker

    device, amp = _device_of(args)
    settings = _settings_with(args, torch_threads=args.threads, device=device, mixed_precision=amp)
    run_worker(settings, max_jobs=args.max_jobs)  # type: ignore[arg-type]
    return 0


def _train_worker(args: argparse.Namespace) -> int:
    from services.prior.training.worker import run_train_worker

    device, amp = _device_of(args)
    settings = _settings_with(args, torch_threads=args.threads, device=device, mixed_precision=amp)
    run_train_worker(settings, max_jobs=args.max_jobs)  # type: ignore[arg-type]
    return 0


def _bench_device(args: argparse.Namespace) -> int:
    from services.prior.evaluation.bench_device import run

    return run(args)


def _bench_server(args: argparse.Namespace) -> int:
    from services.prior.evaluation.bench_server import BenchConfig, bench_prior_server

    cfg = BenchConfig(
        checkpoint=args.checkpoint,
        clients=args.clients,
        requests=args.requests,
        samples=args.samples,
        length_s=args.length_s,
        guidance=args.guidance,
        trajectories=args.trajectories,
        threads=args.threads,
        port=args.port,
    )
    bench_prior_server(cfg)
    return 0


def _add_baseline(ps: argparse._SubParsersAction) -> None:
    """Add ``prior baseline-calib`` (services.prior.evaluation.calibration, docs/prior.md)."""
    b = ps.add_parser(
        "baseline-calib", help="prompt calibration with a human-space model vs the robot-space prior"
    )
    b.add_argument("--checkpoint", type=Path, required=True, help="robot-space prior checkpoint")
    b.add_argument(
        "--human-checkpoint", type=Path, help="human-space checkpoint (trained into with --train-human)"
    )
    b.add_argument(
        "--train-human",
        action="store_true",
        help="train (or resume) the human-space model first, into --human-checkpoint or <out stem>_human",
    )
    b.add_argument("--human-preset", default="demo", help="training preset of --train-human (default demo)")
    b.add_argument("--human-steps", type=int, help="override the preset's steps")
    b.add_argument("--dataset", type=Path, required=True, help="robot-space dataset with source keypoints")
    b.add_argument(
        "--evaluator", type=Path, help="evaluator directory (default <out stem>_evaluator, trained if absent)"
    )
    b.add_argument("--task", default="pick", help="task template whose prompts are used (default pick)")
    b.add_argument("--num-prompts", type=int, default=16)
    b.add_argument("--num-frames", type=int, help="clip length at 20 fps (default: the task's)")
    b.add_argument(
        "--scales", default="", help="comma-separated prompt scale factors (default height ratio × 0.85…1.15)"
    )
    b.add_argument("--preset", default="fast", help="guidance preset of both models (default fast)")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument(
        "--robot-best-of",
        type=int,
        default=1,
        help="also report the robot prior's best of this many per prompt",
    )
    b.add_argument("--batch-size", type=int, default=8, help="clips per retargeting / F_post solve")
    b.add_argument("--retarget-iterations", type=int, help="override the retargeting solver's iterations")
    b.add_argument("--f-post-iterations", type=int, help="override F_post's iterations")
    b.add_argument("--post-opt-iterations", type=int, help="override the post-optimisation's iterations")
    b.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    b.add_argument("--out", type=Path, required=True, help="report .json (a .md table is written beside it)")
    b.set_defaults(func=_baseline)


def _parse_scales(text: str) -> tuple[float, ...]:
    try:
        scales = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise InvalidInput("--scales", f"expected comma-separated numbers, got {text!r}") from None
    if text.strip() and not scales:
        raise InvalidInput("--scales", f"expected comma-separated numbers, got {text!r}")
    return scales


def _baseline(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from services.prior.evaluation.calibration import CalibConfig

    cfg = CalibConfig(
        task=args.task,
        num_prompts=args.num_prompts,
        num_frames=args.num_frames,
        scales=_parse_scales(args.scales),
        preset=args.preset,
        seed=args.seed,
        batch_size=args.batch_size,
        robot_best_of=args.robot_best_of,
        retarget_iterations=args.retarget_iterations,
        f_post_iterations=args.f_post_iterations,
        post_opt_iterations=args.post_opt_iterations,
    )
    cfg.validate()
    if args.threads is not None and args.threads < 1:
        raise InvalidInput("--threads", f"must be >= 1, got {args.threads}")
    if not (args.checkpoint / "config.json").is_file():
        raise InvalidInput("--checkpoint", f"{args.checkpoint} is not a prior checkpoint (no config.json)")
    if args.human_checkpoint is None and not args.train_human:
        raise InvalidInput("--human-checkpoint", "give a human-space checkpoint, or --train-human")
    import torch

    from services.prior.evaluation import calibration as bc
    from services.prior.evaluation.evaluate import load_windows
    from services.prior.training.loop import TRAIN_PRESETS

    torch.set_num_threads(args.threads)
    human_ck = args.human_checkpoint or args.out.with_name(args.out.stem + "_human")
    if args.train_human:
        if args.human_preset not in TRAIN_PRESETS:
            raise InvalidInput(
                "--human-preset", f"unknown preset {args.human_preset!r}; choose from {sorted(TRAIN_PRESETS)}"
            )
        if args.human_steps is not None and args.human_steps < 1:
            raise InvalidInput("--human-steps", f"must be >= 1, got {args.human_steps}")
        tcfg = replace(TRAIN_PRESETS[args.human_preset], seed=args.seed, threads=args.threads)
        if args.human_steps is not None:
            tcfg = replace(tcfg, steps=args.human_steps)
        bc.train_human_model(bc.load_human_data(args.dataset), human_ck, tcfg, args.dataset)
    human_meta = bc.read_human_meta(human_ck)
    windows = load_windows(args.dataset, None)
    evaluator, trained = args.evaluator, False
    if evaluator is None:
        evaluator = args.out.with_name(args.out.stem + "_evaluator")
        if not (evaluator / "config.json").is_file():
            _fit_evaluator(args.dataset, "train", evaluator, {"seed": args.seed})
            trained = True
    report = bc.run_files(
        args.checkpoint,
        human_ck,
        evaluator,
        [w.features for w in windows],
        float(human_meta["retarget_scale"]),
        cfg,
        args.out,
        meta={
            "dataset": str(args.dataset),
            "human_model": human_meta,
            "evaluator_trained_here": trained,
        },
    )
    print(bc.report_markdown(report))
    return 0


def _add_bench(sub: argparse._SubParsersAction) -> None:
    from services.cli.groups import subgroup

    bench = subgroup(sub, "bench", "side-by-side benchmarks against named references")
    p = bench.add_parser("prior", help="omnicontrol preset vs the fast default on the same prompts")
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--num-samples", type=int, default=32)
    p.add_argument("--length-s", type=float, default=10.0)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--omnicontrol-steps", type=int, default=1000, help="steps of the omnicontrol preset")
    p.add_argument("--threads", type=int, help="torch threads")
    p.set_defaults(func=_bench)


def _bench(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from services.prior.evaluation.bench import bench_prior
    from services.prior.sampling.guidance import PRESETS

    omni = replace(PRESETS["omnicontrol"], steps=args.omnicontrol_steps)
    bench_prior(
        args.checkpoint, args.num_samples, args.length_s, args.batch, omnicontrol=omni, threads=args.threads
    )
    return 0


def _train(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from services.prior.training.data import load_mixture
    from services.prior.training.loop import TRAIN_PRESETS, train

    if args.preset not in TRAIN_PRESETS:
        raise InvalidInput("--preset", f"unknown preset {args.preset!r}; choose from {sorted(TRAIN_PRESETS)}")
    cfg = TRAIN_PRESETS[args.preset]
    overrides = {"steps": args.steps, "batch_size": args.batch_size, "lr": args.lr, "threads": args.threads}
    cfg = replace(cfg, seed=args.seed, **{k: v for k, v in overrides.items() if v is not None})
    if args.init_from:
        cfg = replace(cfg, init_from=str(args.init_from))
    device, amp = _device_of(args)
    datasets, weights, mean, std = load_mixture(args.dataset, split="train")
    result = train(
        args.out,
        datasets,
        weights,
        mean,
        std,
        cfg,
        resume=not args.no_resume,
        device=device,
        mixed_precision=amp,
    )
    print(
        json.dumps(
            {
                "checkpoint": str(result.checkpoint),
                "step": result.step,
                "loss_first": result.losses[0] if result.losses else None,
                "loss_last": result.losses[-1] if result.losses else None,
            }
        )
    )
    return 0


def _sample_request(args: argparse.Namespace) -> SampleRequest:
    """``prior sample``'s arguments as a ``protos.api_prior.SampleRequest`` (the HTTP API's body)."""
    from pydantic import ValidationError

    from protos.api_prior import MAX_LENGTH_S, MAX_SAMPLES_PER_REQUEST, ConstraintSpec, SampleRequest
    from protos.tasks import FilterSpec
    from services.prior.sampling.guidance import PRESETS

    if args.preset not in PRESETS:
        raise InvalidInput("--preset", f"unknown preset {args.preset!r}; choose from {sorted(PRESETS)}")
    if not 0 < args.length_s <= MAX_LENGTH_S:
        raise InvalidInput("--length-s", f"must be in (0, {MAX_LENGTH_S:g}] s, got {args.length_s}")
    if not 1 <= args.num_samples <= MAX_SAMPLES_PER_REQUEST:
        raise InvalidInput(
            "--num-samples", f"must be in [1, {MAX_SAMPLES_PER_REQUEST}], got {args.num_samples}"
        )
    if args.max_draws is not None and args.max_draws < args.num_samples:
        raise InvalidInput("--max-draws", f"must be at least --num-samples ({args.num_samples})")
    if not args.text.strip():
        raise InvalidInput("--text", "must not be empty")
    if args.seed < 0:
        raise InvalidInput("--seed", f"must be >= 0, got {args.seed}")
    specs = []
    for i, c in enumerate(args.constraint):
        kp, fr, xyz = parse_constraint(c, i)
        try:
            specs.append(ConstraintSpec(keypoint=kp, frames=list(fr), xyz=xyz))
        except ValidationError as exc:
            err = exc.errors()[0]
            where = str(err["loc"][0]) if err["loc"] else "value"
            raise InvalidInput(f"--constraint[{i}].{where}", err["msg"]) from None
    try:
        return SampleRequest(
            text=args.text,
            length_s=args.length_s,
            constraints=specs,
            num_samples=args.num_samples,
            seed=args.seed,
            guidance=args.preset,
            filters=[FilterSpec(name=n) for n in args.filter],
            default_filters=not args.no_default_filters,
            max_draws=args.max_draws,
        )
    except ValidationError as exc:
        err = exc.errors()[0]
        raise InvalidInput(".".join(str(x) for x in err["loc"]) or "arguments", err["msg"]) from None


def _sample(args: argparse.Namespace) -> int:
    """Sample through the server's own path, without HTTP.

    ``serving``: F_post with the constraints, robot errors, filters, replacement of rejected draws.
    """
    import numpy as np

    from services.prior.sampling.pipeline import load_pipeline
    from services.prior.sampling.serving import answer, merge_outcomes, next_round, prepare, run_batch

    req = _sample_request(args)
    try:
        prepared = prepare(req, args.checkpoint.name, req.num_samples)
    except InvalidInput as exc:
        m = re.match(r"^body\.(constraints|filters)\.(\d+)(.*)$", exc.field)
        flag = f"--{m[1][:-1]}[{m[2]}]{m[3]}" if m else exc.field
        raise InvalidInput(flag, exc.reason) from None
    device, amp = _device_of(args)
    pipe = load_pipeline(args.checkpoint, device=device, mixed_precision=amp)
    rounds: list[BatchOutcome] = []
    while (part := next_round(prepared, rounds)) is not None:
        rounds.extend(run_batch(pipe, [part]))
    outcome = merge_outcomes(rounds)
    response = answer(prepared, outcome)
    args.out.mkdir(parents=True, exist_ok=True)
    summary = []
    assert outcome.trajectories is not None  # prior sample always asks for trajectories
    for i, (traj, res) in enumerate(zip(outcome.trajectories, response.samples, strict=True)):
        path = traj.save(args.out / f"sample_{i:02d}.npz")
        np.savez(
            args.out / f"sample_{i:02d}_features.npz",
            features=outcome.features[i],
            keypoints=outcome.keypoints[i],
        )
        summary.append(
            {
                "file": path.name,
                "constraint_error_m": res.constraint_error_m,
                "decoded_constraint_error_m": res.decoded_constraint_error_m,
                "constraint_errors": [c.model_dump() for c in res.constraint_errors],
                "f_post_error_m": res.f_post_error_m,
                "kept": res.kept,
                "rejected_by": res.rejected_by,
            }
        )
    (args.out / "samples.json").write_text(
        json.dumps(
            {
                "text": args.text,
                "constraints": args.constraint,
                "preset": args.preset,
                "seed": args.seed,
                "filters": response.filters,
                "num_accepted": response.num_accepted,
                "num_rejected": response.num_rejected,
                "timings": response.timings.model_dump(),
                "samples": summary,
            },
            indent=2,
        )
    )
    brief = [
        {k: s[k] for k in ("file", "constraint_error_m", "decoded_constraint_error_m", "kept", "rejected_by")}
        for s in summary
    ]
    print(
        json.dumps(
            {
                "out": str(args.out),
                "num_accepted": response.num_accepted,
                "num_rejected": response.num_rejected,
                "samples": brief,
            }
        )
    )
    return 0


def _add_eval(ps: argparse._SubParsersAction) -> None:
    """Add ``prior eval`` and ``prior train-evaluator`` (``evaluation.evaluate``, docs/prior.md)."""
    e = ps.add_parser("eval", help="FID, R-precision, diversity, control and skating metrics of a checkpoint")
    e.add_argument("--checkpoint", type=Path, required=True, help="prior checkpoint directory")
    e.add_argument("--dataset", type=Path, required=True, help="robot-space dataset directory")
    e.add_argument("--split", default="test", choices=("train", "val", "test"), help="split to evaluate on")
    e.add_argument(
        "--evaluator",
        type=Path,
        help="evaluator directory (default: <out stem>_evaluator, trained on the train split if absent)",
    )
    e.add_argument("--num-samples", type=int, default=32, help="generated clips per row (default 32)")
    e.add_argument("--batch-size", type=int, default=16)
    e.add_argument("--preset", default="fast", help="guidance preset: fast (default) or omnicontrol")
    e.add_argument("--rows", default="text_only,controlled", help="generated rows, comma-separated")
    _device_arguments(e)
    e.add_argument(
        "--control-keypoint",
        action="append",
        metavar="KEYPOINT",
        help="keypoint a controlled sample constrains (repeatable; one drawn per sample; default pelvis)",
    )
    e.add_argument(
        "--control-frames", type=int, default=5, help="ground-truth keyframes per controlled sample"
    )
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", type=Path, required=True, help="report .json (a .md table is written beside it)")
    e.set_defaults(func=_eval)

    t = ps.add_parser("train-evaluator", help="train the robot-space text-motion evaluator used by eval")
    t.add_argument("--dataset", type=Path, required=True, help="robot-space dataset directory")
    t.add_argument("--split", default="train", choices=("train", "val", "test"))
    t.add_argument("--out", type=Path, required=True, help="evaluator directory")
    t.add_argument("--steps", type=int, help="optimiser steps (default 600)")
    t.add_argument("--batch-size", type=int, help="windows per batch (default 32)")
    t.add_argument("--lr", type=float, help="learning rate (default 3e-4)")
    t.add_argument("--seed", type=int, default=0)
    t.set_defaults(func=_train_evaluator)


def _fit_evaluator(dataset: Path, split: str, out: Path, overrides: dict[str, object]) -> dict[str, object]:
    from dataclasses import replace

    from services.prior.evaluation.embedding import EvaluatorTrainConfig, save_evaluator, train_evaluator
    from services.prior.evaluation.evaluate import load_windows

    cfg = replace(EvaluatorTrainConfig(), **{k: v for k, v in overrides.items() if v is not None})
    ev, _ = train_evaluator(load_windows(dataset, split), cfg)
    save_evaluator(out, ev, {"dataset": str(dataset), "split": split})
    return {"evaluator": str(out), **ev.meta}


def _train_evaluator(args: argparse.Namespace) -> int:
    overrides = {"steps": args.steps, "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed}
    print(json.dumps(_fit_evaluator(args.dataset, args.split, args.out, overrides)))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from services.prior.evaluation.evaluate import EvalConfig, load_windows, report_markdown, run_eval

    cfg = EvalConfig(
        num_samples=args.num_samples,
        batch_size=args.batch_size,
        preset=args.preset,
        seed=args.seed,
        rows=tuple(r.strip() for r in args.rows.split(",") if r.strip()),
        control_keypoints=tuple(args.control_keypoint or ("pelvis",)),
        control_frames=args.control_frames,
    )
    cfg.validate()
    windows = load_windows(args.dataset, args.split)
    evaluator, trained = args.evaluator, False
    if evaluator is None:
        evaluator = args.out.with_name(args.out.stem + "_evaluator")
        if not (evaluator / "config.json").is_file():
            _fit_evaluator(args.dataset, "train", evaluator, {"seed": args.seed})
            trained = True
    meta = {"dataset": str(args.dataset), "split": args.split, "evaluator_trained_here": trained}
    device, amp = _device_of(args)
    report = run_eval(
        args.checkpoint, evaluator, windows, args.out, cfg, meta=meta, device=device, mixed_precision=amp
    )
    print(report_markdown(report))
    return 0
