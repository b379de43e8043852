"""Training the prior: x0-prediction diffusion loss with text dropout and random spatial hints.

The loop (``train``) is written out: sample a mixture batch, diffuse at a uniform random step,
predict x0 with the text dropped with probability ``text_dropout`` and random hints, masked MSE,
AdamW step with gradient clipping, EMA, TensorBoard scalars, periodic checkpoints, resume.
An optional ``on_step`` hook sees every step's loss and may ask for a checkpoint now (``"save"``)
or for one and a stop (``"stop"``): the queued training job saves on a timer and stops on cancel.
"""

from __future__ import annotations

import copy
import logging
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from services.common.devices import autocast, torch_device
from services.prior.model.checkpoint import load_checkpoint, load_mdm_weights, save_checkpoint
from services.prior.model.network import PRESETS, ControlledMotionModel, ModelConfig
from services.prior.model.schedule import CosineSchedule, ScheduleConfig
from services.prior.model.text_encoder import TextEncoderLike, get_text_encoder
from services.prior.training.data import MixtureSampler, MotionClip, sample_hints

__all__ = ["TRAIN_PRESETS", "StepAction", "StepHook", "TrainConfig", "TrainResult", "train"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Training options (stored in the checkpoint)."""

    model: str = "demo"
    """Model preset name (``services.prior.model.network.PRESETS``)."""
    steps: int = 3000
    """Optimiser steps."""
    batch_size: int = 32
    """Clips per batch."""
    lr: float = 2e-4
    """AdamW learning rate (paper, fine-tuning from MDM: 1e-5)."""
    weight_decay: float = 0.0
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    ema_decay: float | None = 0.999
    """EMA of the weights (None: off)."""
    hint_none_prob: float = 0.1
    """Fraction of rows trained without any hint."""
    checkpoint_every: int = 1000
    """Steps between checkpoints."""
    log_every: int = 50
    """Steps between TensorBoard scalars."""
    seed: int = 0
    """Seeds data order, noise, hints and dropout."""
    text_encoder: str = "minilm"
    """Text encoder name."""
    init_from: str | None = None
    """Optional MDM checkpoint to initialise the base branch."""
    threads: int | None = None
    """torch intra-op threads (None: torch's default)."""
    min_crop: int | None = None
    """Train on random crops of at least this many frames (None: whole clips)."""


TRAIN_PRESETS: dict[str, TrainConfig] = {
    "demo": TrainConfig(model="demo", steps=1200, batch_size=16, lr=3e-4, min_crop=40, checkpoint_every=400),
    "paper": TrainConfig(model="paper", steps=200_000, batch_size=64, lr=1e-4),
    "tiny": TrainConfig(
        model="tiny", steps=300, batch_size=8, lr=1e-3, ema_decay=None, checkpoint_every=10**9
    ),
}
"""``demo``: the demo dataset on a 2-core CPU in ≤ 15 min; ``paper``: the paper's model, for a GPU;
``tiny``: tests."""


StepAction = Literal["save", "stop"]
"""What a step hook may ask for: a checkpoint now, or a checkpoint and the end of training."""

StepHook = Callable[[int, float], "StepAction | None"]
"""``on_step(step, loss)`` after each optimiser step (``step`` counts from 1, resumes continue it)."""


@dataclass
class TrainResult:
    """Where training ended."""

    checkpoint: Path
    step: int
    losses: list[float] = field(default_factory=list)
    """Loss of every step of this call (not of earlier, resumed-from runs)."""
    stopped: bool = False
    """Whether ``on_step`` stopped training before ``config.steps`` (a checkpoint was saved)."""


def train(
    out: Path,
    datasets: dict[str, list[MotionClip]],
    weights: dict[str, float],
    mean: np.ndarray,
    std: np.ndarray,
    config: TrainConfig,
    resume: bool = True,
    model_config: ModelConfig | None = None,
    progress: bool = True,
    on_step: StepHook | None = None,
    device: str = "cpu",
    mixed_precision: bool = False,
    text_encoder: TextEncoderLike | None = None,
) -> TrainResult:
    """Train (or resume) a prior into the checkpoint directory ``out``.

    Args:
        out: Checkpoint directory; resumed from when it holds one and ``resume``.
        datasets: Clips per dataset name.
        weights: Mixture weight per dataset name.
        mean: (263,) feature mean.
        std: (263,) feature std.
        config: Training options.
        resume: Continue from the checkpoint in ``out`` (its step, weights, optimiser state).
        model_config: Architecture (default: the preset ``config.model``).
        progress: Show a progress bar.
        on_step: Hook after each step; ``"save"`` saves a checkpoint now, ``"stop"`` saves and returns.
        device: Where the model trains (``cpu``, ``cuda[:N]``). Data, noise, timesteps and hints
            are drawn on the CPU from the seeded generator and moved, so a seed gives the same
            batches on every device; checkpoints load on any device (``map_location``).
        mixed_precision: bf16 autocast for the transformer's forward (loss and optimiser float32).
        text_encoder: Encoder to use instead of ``config.text_encoder``'s (benchmarks without the
            MiniLM weights); anything with ``dim`` and ``__call__(texts) -> (B, dim)``.

    Under ``torchrun`` (``WORLD_SIZE`` > 1) this is data-parallel training: every rank draws its
    own batches, gradients are averaged (``DistributedDataParallel``), rank 0 writes checkpoints
    and scalars; ``config.batch_size`` is per rank.
    """
    rank, world, dev = _distributed(torch_device(device))
    if world > 1 and on_step is not None:
        raise ValueError(
            "a step hook (train worker) is for single-process training; run torchrun without one"
        )
    if config.threads:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)  # the same initial weights on every rank (DDP also broadcasts rank 0's)
    gen = torch.Generator().manual_seed(config.seed + _RANK_SEED_STRIDE * rank)  # each rank its own draws
    sched = CosineSchedule(ScheduleConfig())
    encoder = text_encoder or get_text_encoder(config.text_encoder)
    mcfg = model_config or PRESETS[config.model]
    mcfg = ModelConfig(**{**asdict(mcfg), "text_dim": encoder.dim})
    step = 0
    if resume and (out / "config.json").is_file():
        ck = load_checkpoint(out, with_optimizer=True)
        model, step = ck.model.to(dev), ck.step
        log.info("resuming %s at step %d", out, step)
    else:
        model = ControlledMotionModel(mcfg)
        if config.init_from:
            keys = load_mdm_weights(model, Path(config.init_from))
            log.info("initialised %d tensors from %s", len(keys), config.init_from)
        model = model.to(dev)
        ck = None
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    if ck is not None and ck.optim_state is not None:
        opt.load_state_dict(ck.optim_state)
    ema = None
    if config.ema_decay is not None:
        ema = copy.deepcopy(model).eval()
        if ck is not None and ck.ema is not None:
            ema.load_state_dict(ck.ema)
    sampler = MixtureSampler(
        datasets,
        weights,
        mean,
        std,
        seed=config.seed + step + _RANK_SEED_STRIDE * rank,
        min_crop=config.min_crop,
    )
    net: torch.nn.Module = model
    if world > 1:  # gradients all-reduced (averaged) across ranks at every step
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model, device_ids=[dev.index] if dev.type == "cuda" else None)
    mean_t, std_t = torch.as_tensor(mean), torch.as_tensor(std)
    writer = None
    try:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(out / "tb")) if rank == 0 else None
    except ImportError:  # pragma: no cover - tensorboard is a dependency
        log.warning("tensorboard not available; no scalars written")
    losses: list[float] = []
    extra = {
        "train": asdict(config),
        "datasets": {k: len(v) for k, v in datasets.items()},
        "weights": weights,
    }
    bar = tqdm(
        total=config.steps, initial=step, desc="prior train", disable=not progress or rank != 0, unit="step"
    )
    model.train()
    t0 = time.perf_counter()
    stopped = False
    while step < config.steps:
        batch = sampler.batch(config.batch_size)
        B = batch.x0.shape[0]
        t_idx = torch.randint(0, len(sched), (B,), generator=gen)
        noise = torch.randn(batch.x0.shape, generator=gen)
        xt = sched.q_sample(batch.x0, t_idx, noise)
        keep = (torch.rand(B, generator=gen) >= mcfg.text_dropout).float()
        raw = batch.x0 * std_t + mean_t
        hint, hmask = sample_hints(raw, batch.frame_mask, gen, config.hint_none_prob)
        x0, fmask = batch.x0.to(dev), batch.frame_mask.to(dev)
        with autocast(dev, mixed_precision):
            pred = net(
                xt.to(dev),
                sched.timesteps[t_idx].to(dev),
                encoder(batch.texts).to(dev),
                fmask,
                keep.to(dev),
                None if hint is None else hint.to(dev),
                None if hmask is None else hmask.to(dev),
            )
        m = fmask[..., None].float()
        loss = (((pred.float() - x0) ** 2) * m).sum() / (m.sum() * x0.shape[-1])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        opt.step()
        step += 1
        if ema is not None:
            with torch.no_grad():
                for pe, pm in zip(ema.parameters(), model.parameters(), strict=True):
                    pe.lerp_(pm, 1.0 - config.ema_decay)  # type: ignore[operator]
        losses.append(float(loss.detach()))
        bar.update(1)
        if step % config.log_every == 0:
            recent = float(np.mean(losses[-config.log_every :]))
            bar.set_postfix(loss=f"{recent:.4f}")
            if writer is not None:
                writer.add_scalar("train/loss", recent, step)
                writer.add_scalar("train/steps_per_s", step / (time.perf_counter() - t0), step)
        action = on_step(step, losses[-1]) if on_step is not None else None
        due = step % config.checkpoint_every == 0 or step == config.steps or action is not None
        if due and rank == 0:  # one writer; every rank holds the same weights
            save_checkpoint(
                out,
                model,
                mean_t,
                std_t,
                sched.config,
                config.text_encoder,
                step,
                extra,
                ema=None if ema is None else ema.state_dict(),
                optimizer=opt,
            )
        if action == "stop":
            stopped = True
            break
    bar.close()
    if writer is not None:
        writer.close()
    if rank == 0 and not (out / "config.json").is_file():  # resumed at or past the final step
        save_checkpoint(
            out, model, mean_t, std_t, sched.config, config.text_encoder, step, extra, optimizer=opt
        )
    if world > 1:
        import torch.distributed as dist

        dist.barrier()  # rank 0's checkpoint is on disk before any rank returns
    return TrainResult(out, step, losses, stopped)


_RANK_SEED_STRIDE = 1_000_003
"""Seed offset between ranks of a distributed training (data order, noise, hints, dropout)."""


def _distributed(dev: torch.device) -> tuple[int, int, torch.device]:
    """``(rank, world size, device)`` of this process; data parallel under ``torchrun``.

    With ``WORLD_SIZE`` > 1 (``torchrun --nproc_per_node N -m services.cli prior train …``) the
    process group is NCCL on CUDA — each rank on ``cuda:LOCAL_RANK`` — and gloo on the CPU (two
    CPU processes work, which is how it is tested). One process: ``(0, 1, dev)``.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, dev
    import torch.distributed as dist

    if dev.type == "cuda":
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return dist.get_rank(), dist.get_world_size(), dev
