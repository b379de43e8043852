"""The sampling pipeline: model + schedule + text encoder + feature statistics, its loop written out.

``PriorPipeline.sample`` draws B clips of N frames for B texts with optional spatial constraints,
classifier-free guidance (conditional and unconditional passes batched into one forward), and a
guidance preset (``services.prior.sampling.guidance.PRESETS``).

Devices: the pipeline runs on ``device`` (``cpu`` by default; ``cuda[:N]``). Noise is drawn on
the CPU from the caller's generators and moved, so a seed gives the same draw on every device (up
to float rounding); with ``mixed_precision`` the transformer's forward runs under bf16 autocast
while the guidance gradients stay float32. Outputs come back on the CPU.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from protos.motion import decode_keypoints_torch
from services.common.devices import autocast, torch_device
from services.prior.model.network import ControlledMotionModel
from services.prior.model.schedule import CosineSchedule
from services.prior.sampling.guidance import (
    GuidancePreset,
    bone_lengths,
    bone_loss,
    constraint_error,
    constraint_loss,
    omnicontrol_step,
)

__all__ = ["PriorPipeline", "SampleOutput", "load_pipeline"]

TextEncoderFn = Callable[[Sequence[str]], torch.Tensor]
Generators = torch.Generator | Sequence[torch.Generator] | None
"""One RNG for the whole batch, one per row (a row's noise then does not depend on its batch), or None."""


def _randn(shape: tuple[int, ...], generator: Generators) -> torch.Tensor:
    """Standard normal noise of ``shape`` (B, ...); with one generator per row, row b uses generator b."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator)
    if len(generator) != shape[0]:
        raise ValueError(f"expected {shape[0]} generators (one per row), got {len(generator)}")
    return torch.stack([torch.randn(shape[1:], generator=g) for g in generator])


@dataclass
class SampleOutput:
    """What ``sample`` returns.

    Attributes:
        features: (B, N, 263) unnormalised features.
        keypoints: (B, N, 22, 3) decoded keypoints, start frame, m.
        control_error_m: (B,) mean L2 on constrained entries (0 where unconstrained).
        timings: seconds per phase.
    """

    features: torch.Tensor
    keypoints: torch.Tensor
    control_error_m: torch.Tensor
    timings: dict[str, float] = field(default_factory=dict)


class PriorPipeline:
    """Holds a trained prior and samples from it."""

    def __init__(
        self,
        model: ControlledMotionModel,
        schedule: CosineSchedule,
        mean: torch.Tensor,
        std: torch.Tensor,
        text_encoder: TextEncoderFn,
        device: str | torch.device = "cpu",
        mixed_precision: bool = False,
    ) -> None:
        self.device = device if isinstance(device, torch.device) else torch_device(device)
        self.mixed_precision = mixed_precision
        self.model = model.eval().to(self.device)
        self.schedule = schedule
        self.mean = mean.float().to(self.device)
        self.std = std.float().to(self.device)
        self.encode_text = text_encoder
        self._respaced: dict[int, CosineSchedule] = {}

    def _sched(self, steps: int) -> CosineSchedule:
        if steps not in self._respaced:
            self._respaced[steps] = self.schedule.respace(steps)
        return self._respaced[steps]

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised → raw features."""
        return x * self.std + self.mean

    def _predict_x0(self, x, t, emb, fmask, hint, hmask, cfg_scale):  # type: ignore[no-untyped-def]
        B = x.shape[0]
        tt = torch.full((2 * B,), int(t), dtype=torch.long, device=x.device)
        keep = torch.cat([torch.ones(B, device=x.device), torch.zeros(B, device=x.device)])
        h2 = None if hint is None else torch.cat([hint, hint])
        m2 = None if hmask is None else torch.cat([hmask, hmask])
        with autocast(self.device, self.mixed_precision):
            out = self.model(
                torch.cat([x, x]), tt, torch.cat([emb, emb]), torch.cat([fmask, fmask]), keep, h2, m2
            )
        out = out.float()
        cond, uncond = out[:B], out[B:]
        return uncond + cfg_scale * (cond - uncond)

    def _guide_mean(self, x: torch.Tensor, hint, hmask, iters: int, step: torch.Tensor) -> torch.Tensor:  # type: ignore[no-untyped-def]
        """OmniControl: gradient steps on the normalised posterior mean, loss Σ‖p − c‖₂."""
        for _ in range(iters):
            with torch.enable_grad():
                xg = x.detach().requires_grad_(True)
                loss = constraint_loss(decode_keypoints_torch(self.denormalize(xg)), hint, hmask)
                (grad,) = torch.autograd.grad(loss.sum(), xg)
            x = x.detach() - step * grad
        return x.detach()

    def _guide_x0(
        self,
        x: torch.Tensor,
        hint: torch.Tensor,
        hmask: torch.Tensor,
        iters: int,
        lr: float,
        tol: float = 0.0,
        bone_weight: float = 0.0,
    ) -> torch.Tensor:
        """Adam on the *raw* features of an x0 estimate towards the constraints (squared L2).

        Raw units make the step size a distance (m per step) whatever the feature statistics,
        and Adam's per-dim scaling copes with the root dims' leverage (a root velocity moves
        every later frame). With ``bone_weight`` > 0 the bone lengths of the estimate are held
        (``guidance.bone_loss``), so the skeleton follows a dragged keypoint. With ``tol`` > 0 a
        row stops as soon as every one of its constrained entries is within ``tol`` (checked every
        10 iterations) and leaves the computation, so one hard row does not keep a batch busy.
        """
        raw = self.denormalize(x).detach()
        bones0 = bone_lengths(decode_keypoints_torch(raw)).detach() if bone_weight > 0 else None
        m = torch.zeros_like(raw)
        v = torch.zeros_like(raw)
        w = hmask.to(raw.dtype)
        rows = torch.arange(raw.shape[0], device=raw.device)  # rows still being refined
        for i in range(iters):
            r = raw[rows]
            with torch.enable_grad():
                rg = r.requires_grad_(True)
                kp = decode_keypoints_torch(rg)
                d2 = ((kp - hint[rows]) ** 2).sum(-1) * w[rows]
                loss = d2.sum()
                if bones0 is not None:
                    loss = loss + bone_weight * bone_loss(kp, bones0[rows]).sum()
                (grad,) = torch.autograd.grad(loss, rg)
            if tol > 0 and i % 10 == 0:  # each row stops on its own once all its entries are within tol
                open_ = d2.detach().flatten(1).amax(dim=1) >= tol * tol
                if not bool(open_.any()):
                    break
                rows, r, grad = rows[open_], r[open_], grad[open_]
            mi = 0.9 * m[rows] + 0.1 * grad
            vi = 0.999 * v[rows] + 0.001 * grad * grad
            m[rows], v[rows] = mi, vi
            step = lr * (0.5 * (1 + math.cos(math.pi * i / max(iters, 1))) * 0.9 + 0.1)
            raw[rows] = r.detach() - step * (mi / (1 - 0.9 ** (i + 1))) / (
                (vi / (1 - 0.999 ** (i + 1))).sqrt() + 1e-8
            )
        return ((raw.detach() - self.mean) / self.std).detach()

    @torch.no_grad()
    def sample(
        self,
        texts: Sequence[str],
        num_frames: int,
        preset: GuidancePreset,
        hint: torch.Tensor | None = None,
        hint_mask: torch.Tensor | None = None,
        generator: Generators = None,
    ) -> SampleOutput:
        """Draw one clip per text.

        Args:
            texts: (B,) prompts.
            num_frames: N ≤ 200 frames at 20 fps.
            preset: Sampler and guidance settings.
            hint: (B, N, 22, 3) targets in the start frame, m, or None.
            hint_mask: (B, N, 22) bool, or None.
            generator: Seeded RNG for reproducible draws, or one per row (a request's samples then
                come out the same whatever else shares the batch, up to float rounding and the
                final refinement's batch-wide early stop).
        """
        t0 = time.perf_counter()
        B = len(texts)
        dev = self.device
        emb = self.encode_text(texts).to(dev)
        t_text = time.perf_counter()
        fmask = torch.ones(B, num_frames, dtype=torch.bool, device=dev)
        guided = hint is not None and hint_mask is not None and bool(hint_mask.any())
        if not guided:
            hint = hint_mask = None
        else:
            hint, hint_mask = hint.to(dev), hint_mask.to(dev)  # type: ignore[union-attr]
        sched = self._sched(preset.steps)
        x = _randn((B, num_frames, self.mean.numel()), generator).to(dev)
        for i in reversed(range(len(sched))):
            t = int(sched.timesteps[i])
            x0 = self._predict_x0(x, t, emb, fmask, hint, hint_mask, preset.cfg_scale)
            iters = preset.late_inner_iters if t < preset.late_step else preset.inner_iters
            if guided and preset.target == "x0":
                x0 = self._guide_x0(
                    x0, hint, hint_mask, iters, preset.step_scale, bone_weight=preset.bone_weight
                )
            if preset.sampler == "ddpm":
                mean = sched.posterior_mean_coef1[i].float() * x0 + sched.posterior_mean_coef2[i].float() * x
                var = float(sched.posterior_variance[i])
                if guided and preset.target == "mean":
                    scale = omnicontrol_step(hint_mask, var, preset)  # type: ignore[arg-type]
                    mean = self._guide_mean(mean, hint, hint_mask, iters, scale)
                noise = _randn(tuple(x.shape), generator).to(dev) if i > 0 else torch.zeros_like(x)
                x = mean + (var**0.5) * noise
            else:
                a = float(sched.alphas_cumprod[i])
                a_prev = float(sched.alphas_cumprod_prev[i])
                eps = (x - a**0.5 * x0) / (1 - a) ** 0.5
                x = a_prev**0.5 * x0 + (1 - a_prev) ** 0.5 * eps if i > 0 else x0
        if guided and preset.final_iters:
            x = self._guide_x0(
                x,
                hint,  # type: ignore[arg-type]
                hint_mask,  # type: ignore[arg-type]
                preset.final_iters,
                preset.step_scale,
                preset.tolerance_m,
                preset.bone_weight,
            )
        t_loop = time.perf_counter()
        feats = self.denormalize(x)
        kp = decode_keypoints_torch(feats)
        err = constraint_error(feats, hint, hint_mask) if guided else torch.zeros(B)  # type: ignore[arg-type]
        timings = {"text_s": t_text - t0, "denoise_s": t_loop - t_text, "total_s": time.perf_counter() - t0}
        return SampleOutput(feats.cpu(), kp.cpu(), err.cpu(), timings)


def load_pipeline(
    path: object, use_ema: bool = True, device: str = "cpu", mixed_precision: bool = False
) -> PriorPipeline:
    """A pipeline from a checkpoint directory (EMA weights when present and ``use_ema``).

    The checkpoint loads on the CPU whatever device it was trained on, then moves to ``device``
    (``torch_device``: InvalidInput "device" for one this machine lacks).
    """
    from pathlib import Path

    from services.prior.model.checkpoint import load_checkpoint
    from services.prior.model.text_encoder import get_text_encoder

    dev = torch_device(device)
    ck = load_checkpoint(Path(str(path)))
    if use_ema and ck.ema is not None:
        ck.model.load_state_dict(ck.ema)
    return PriorPipeline(
        ck.model,
        CosineSchedule(ck.schedule),
        ck.mean,
        ck.std,
        get_text_encoder(ck.text_encoder),
        device=dev,
        mixed_precision=mixed_precision,
    )
