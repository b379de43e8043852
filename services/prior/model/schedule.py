"""The cosine noise schedule (Nichol & Dhariwal 2021) with respacing, as MDM/OmniControl train it.

One schedule per module (diffusers' habit): a serialisable config, the per-step constants, and
``respace`` to sample with any subset of the training steps (DDPM/DDIM with fewer steps).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch

__all__ = ["CosineSchedule", "ScheduleConfig"]


@dataclass(frozen=True)
class ScheduleConfig:
    """Serialisable schedule settings."""

    num_train_steps: int = 1000
    """Diffusion steps in training (paper: 1000)."""
    s: float = 0.008
    """Cosine offset of Nichol & Dhariwal."""
    max_beta: float = 0.999
    """Clip of β_t."""

    def to_dict(self) -> dict:
        """JSON-ready view."""
        return asdict(self)


class CosineSchedule:
    """Per-step constants of a (possibly respaced) cosine schedule, float64.

    Attributes:
        timesteps: (S,) training-step index of each sampling step, increasing.
        alphas_cumprod: (S,) ᾱ at those steps.
        betas: (S,) β of the respaced chain.
    """

    def __init__(self, config: ScheduleConfig | None = None, timesteps: list[int] | None = None) -> None:
        self.config = config or ScheduleConfig()
        T = self.config.num_train_steps

        def f(t: float) -> float:
            return math.cos((t / T + self.config.s) / (1 + self.config.s) * math.pi / 2) ** 2

        betas = [min(1 - f(i + 1) / f(i), self.config.max_beta) for i in range(T)]
        full = torch.cumprod(1.0 - torch.tensor(betas, dtype=torch.float64), dim=0)
        steps = list(range(T)) if timesteps is None else sorted(timesteps)
        if not steps or steps[0] < 0 or steps[-1] >= T:
            raise ValueError(f"timesteps must be within [0, {T}), got {steps[:3]}...")
        self.timesteps = torch.tensor(steps, dtype=torch.long)
        self.alphas_cumprod = full[self.timesteps]
        prev = torch.cat([torch.ones(1, dtype=torch.float64), self.alphas_cumprod[:-1]])
        self.alphas_cumprod_prev = prev
        self.betas = 1.0 - self.alphas_cumprod / prev
        # posterior q(x_{s-1} | x_s, x0)
        self.posterior_variance = self.betas * (1.0 - prev) / (1.0 - self.alphas_cumprod)
        self.posterior_mean_coef1 = self.betas * prev.sqrt() / (1.0 - self.alphas_cumprod)
        self.posterior_mean_coef2 = (1.0 - prev) * (1.0 - self.betas).sqrt() / (1.0 - self.alphas_cumprod)

    def respace(self, num_steps: int) -> CosineSchedule:
        """The same schedule sampled at ``num_steps`` evenly spaced training steps."""
        T = self.config.num_train_steps
        if not 1 <= num_steps <= T:
            raise ValueError(f"num_steps must be in [1, {T}], got {num_steps}")
        steps = sorted({round(i * (T - 1) / max(num_steps - 1, 1)) for i in range(num_steps)})
        return CosineSchedule(self.config, steps)

    def __len__(self) -> int:
        return int(self.timesteps.numel())

    def q_sample(self, x0: torch.Tensor, step: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Diffuse x0 to (respaced) step indices ``step`` (B,)."""
        a = self.alphas_cumprod.to(x0.device)[step].to(x0.dtype).view(-1, *([1] * (x0.dim() - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise
