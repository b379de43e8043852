"""Cosine schedule and respacing."""

from __future__ import annotations

import pytest
import torch

from services.prior.model.schedule import CosineSchedule


def test_cosine_schedule_decreases_from_one_to_zero() -> None:
    s = CosineSchedule()
    a = s.alphas_cumprod
    assert len(s) == 1000
    assert a[0] > 0.999 and a[-1] < 1e-3
    assert bool((a[1:] < a[:-1]).all())


def test_respacing_keeps_the_marginals() -> None:
    full = CosineSchedule()
    r = full.respace(20)
    assert len(r) == 20
    assert int(r.timesteps[0]) == 0 and int(r.timesteps[-1]) == 999
    torch.testing.assert_close(r.alphas_cumprod, full.alphas_cumprod[r.timesteps])
    # the respaced chain's betas compose to the same cumulative product
    torch.testing.assert_close(torch.cumprod(1 - r.betas, 0), r.alphas_cumprod)
    with pytest.raises(ValueError):
        full.respace(0)


def test_q_sample_matches_the_marginal() -> None:
    s = CosineSchedule()
    x0 = torch.ones(4, 3, 2)
    noise = torch.zeros_like(x0)
    xt = s.q_sample(x0, torch.tensor([0, 10, 500, 999]), noise)
    torch.testing.assert_close(xt[:, 0, 0], s.alphas_cumprod[[0, 10, 500, 999]].sqrt().float())
