"""The prior on a GPU against the CPU, in one run: training steps/s and ``fast``-preset s/sample.

``python -m services.prior.evaluation.bench_device [--device cuda] [--quick]`` (or ``dreamctl bench
prior-device``) prints one JSON line per figure, each with the device arm (``ours``), the CPU arm on the
same input (``reference``), their ``ratio`` (ours / reference) and the ``speedup`` over the CPU:

- ``prior_train_steps_per_s``: optimiser steps of the ``paper`` model (``model.PRESETS``), batch
  64 of 120-frame clips, hints and CFG dropout as in training, on ``--device`` and on the CPU.
- ``prior_fast_s_per_sample``: seconds per sample of the ``fast`` guidance preset, 8 clips of 120
  frames with a right-wrist keyframe constraint (the denoising loop; no F_post).

What it leaves out so that it runs on a machine with only torch (the GPU machine this project
can use has no package index and a 64 MiB file budget): the text encoder (a fixed random
embedding per prompt, :class:`~services.prior.model.text_encoder.FixedTextEncoder`, instead of MiniLM's
weights) and real data (random 263-dim features; a step's cost does not depend on the values).
The model is freshly initialised; sampling time does not depend on the weights. Without CUDA the
device arm is the CPU (``device`` says which ran), so the script still runs as written.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from protos.errors import InvalidInput

if TYPE_CHECKING:  # pragma: no cover
    from services.prior.training.data import MotionClip

__all__ = ["add_arguments", "bench_sampling", "bench_training", "main", "run"]

_FRAMES = 120
_PROMPTS = ("a person punches with the right hand", "a person walks forward", "a person squats down")


def _clips(n: int, seed: int) -> list[MotionClip]:
    import numpy as np

    from services.prior.training.data import MotionClip

    rng = np.random.default_rng(seed)
    return [
        MotionClip(rng.normal(0.0, 0.3, (_FRAMES, 263)).astype(np.float32), (_PROMPTS[i % 3],))
        for i in range(n)
    ]


def bench_training(device: str, model: str, steps: int, batch_size: int, amp: bool = False) -> dict[str, Any]:
    """Steps/s over ``steps`` steps of ``train`` itself (its real loop), after one warm-up step.

    Timed between the hook calls of the first and the last step (each step ends with the loss
    read back, which synchronises the device), so set-up and the final checkpoint are not timed.
    """
    import numpy as np

    from services.prior.model.text_encoder import FixedTextEncoder
    from services.prior.training.loop import TRAIN_PRESETS, train

    clips = _clips(4 * batch_size, 0)
    mean, std = np.zeros(263, np.float32), np.ones(263, np.float32)
    cfg = replace(
        TRAIN_PRESETS["paper"],
        model=model,
        steps=1 + steps,
        batch_size=batch_size,
        checkpoint_every=10**9,
        ema_decay=None,
    )
    stamps: list[float] = []

    def hook(step: int, loss: float) -> None:
        stamps.append(time.perf_counter())

    with tempfile.TemporaryDirectory() as tmp:
        train(
            Path(tmp) / "ck",
            {"bench": clips},
            {"bench": 1.0},
            mean,
            std,
            cfg,
            progress=False,
            on_step=hook,
            device=device,
            mixed_precision=amp,
            text_encoder=FixedTextEncoder(),
        )
    wall = stamps[-1] - stamps[0]
    return {"steps": steps, "wall_s": wall, "value": steps / wall}


def bench_sampling(
    device: str, model: str, num_samples: int, steps: int | None, amp: bool = False
) -> dict[str, Any]:
    """Seconds per sample of the ``fast`` preset (``steps`` overrides its DDIM steps, for quick runs)."""
    import torch

    from protos.embodiment import FEATURE_KEYPOINT_NAMES
    from services.prior.model.network import PRESETS, ControlledMotionModel, ModelConfig
    from services.prior.model.schedule import CosineSchedule, ScheduleConfig
    from services.prior.model.text_encoder import FixedTextEncoder
    from services.prior.sampling.guidance import PRESETS as GUIDANCE
    from services.prior.sampling.pipeline import PriorPipeline

    cfg = ModelConfig(**{**PRESETS[model].to_dict(), "text_dim": 384})
    torch.manual_seed(0)
    pipe = PriorPipeline(
        ControlledMotionModel(cfg),
        CosineSchedule(ScheduleConfig()),
        torch.zeros(263),
        torch.ones(263),
        FixedTextEncoder(),
        device=device,
        mixed_precision=amp,
    )
    preset = GUIDANCE["fast"] if steps is None else replace(GUIDANCE["fast"], steps=steps)
    hint = torch.zeros(num_samples, _FRAMES, 22, 3)
    mask = torch.zeros(num_samples, _FRAMES, 22, dtype=torch.bool)
    wrist = FEATURE_KEYPOINT_NAMES.index("right_wrist")
    mask[:, 80, wrist] = True  # a right-wrist keyframe at frame 80 (4 s)
    hint[:, 80, wrist] = torch.tensor([0.45, -0.1, 1.0])
    texts = [_PROMPTS[i % 3] for i in range(num_samples)]
    pipe.sample(texts[:1], _FRAMES, replace(preset, steps=2), hint[:1], mask[:1])  # warm-up
    t0 = time.perf_counter()
    pipe.sample(texts, _FRAMES, preset, hint, mask, torch.Generator().manual_seed(0))
    wall = time.perf_counter() - t0
    return {"samples": num_samples, "wall_s": wall, "value": wall / num_samples}


def _line(
    figure: str,
    unit: str,
    device: str,
    ours: dict[str, Any],
    cpu: dict[str, Any],
    higher_better: bool,
    **extra: Any,
) -> str:
    import torch

    from services.common.devices import torch_device

    return json.dumps(
        {
            "figure": figure,
            "unit": unit,
            "device": device,
            "device_name": torch.cuda.get_device_name(torch_device(device))
            if device.startswith("cuda")
            else "cpu",
            "ours": ours,
            "reference": {"device": "cpu", **cpu},
            "ratio": ours["value"] / cpu["value"],
            "speedup": ours["value"] / cpu["value"] if higher_better else cpu["value"] / ours["value"],
            **extra,
        }
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options (``python -m services.prior.evaluation.bench_device``, ``dreamctl bench prior-device``)."""
    p.add_argument("--device", default="auto", help="auto (cuda if available, else cpu), cpu, cuda, cuda:N")
    p.add_argument("--model", default="paper", help="model preset (default paper)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--train-steps", type=int, default=50, help="timed steps on the device")
    p.add_argument("--cpu-train-steps", type=int, default=3, help="timed steps of the CPU arm")
    p.add_argument("--samples", type=int, default=8)
    p.add_argument("--cpu-samples", type=int, default=2)
    p.add_argument("--mixed-precision", action="store_true", help="bf16 autocast on the device arm")
    p.add_argument("--quick", action="store_true", help="tiny model and few steps (tests, CPU checks)")


def run(args: argparse.Namespace) -> int:
    """Run both figures; one JSON line each."""
    import torch

    from services.common.devices import torch_device

    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    torch_device(device, "--device")
    steps = None
    if args.quick:
        args.model, args.batch_size, args.train_steps, args.cpu_train_steps = "tiny", 4, 2, 2
        args.samples, args.cpu_samples, steps = 2, 1, 3
    ours = bench_training(device, args.model, args.train_steps, args.batch_size, args.mixed_precision)
    cpu = bench_training("cpu", args.model, args.cpu_train_steps, args.batch_size)
    extra = {"model": args.model, "batch_size": args.batch_size, "mixed_precision": args.mixed_precision}
    print(_line("prior_train_steps_per_s", "steps/s", device, ours, cpu, True, **extra), flush=True)
    ours = bench_sampling(device, args.model, args.samples, steps, args.mixed_precision)
    cpu = bench_sampling("cpu", args.model, args.cpu_samples, steps)
    extra = {
        "model": args.model,
        "frames": _FRAMES,
        "preset": "fast",
        "mixed_precision": args.mixed_precision,
    }
    print(_line("prior_fast_s_per_sample", "s/sample", device, ours, cpu, False, **extra), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Command-line entry (``python -m services.prior.evaluation.bench_device``)."""
    p = argparse.ArgumentParser(prog="bench_device", description=(__doc__ or "").splitlines()[0])
    add_arguments(p)
    try:
        return run(p.parse_args(argv))
    except InvalidInput as exc:
        print(f"bench_device: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
