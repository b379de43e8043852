"""Config-listed MDP terms: a task's rewards, terminations and privileged critic inputs.

A task config holds tuples of these (mjlab's manager-term configs, without the managers): the env
iterates them, so adding or reweighting a term is an edit of the task's config, not of the env.
Every function is pure, ``fn(view, **params)`` on a :class:`~services.trainer.mdp.view.StepView`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from services.trainer.mdp.view import StepView

__all__ = ["CriticTerm", "RewardTerm", "TerminationTerm"]


@dataclass(frozen=True)
class RewardTerm:
    """``weight · fn(view, **params)`` (N,), summed over terms and scaled by the policy step.

    Rewards are rates (per second, as mjlab's reward manager): the env multiplies the weighted sum
    by the policy step ``dt`` so that returns do not depend on the control rate, and a one-step
    event such as the termination penalty counts ``weight · dt``.
    """

    name: str
    fn: Callable[..., torch.Tensor]
    weight: float
    params: Mapping[str, Any] = field(default_factory=dict)

    def __call__(self, view: StepView) -> torch.Tensor:
        """The unweighted term (N,)."""
        return self.fn(view, **self.params)


@dataclass(frozen=True)
class TerminationTerm:
    """``fn(view, **params)`` (N,) bool: ends the episode as a failure (not a time-out)."""

    name: str
    fn: Callable[..., torch.Tensor]
    params: Mapping[str, Any] = field(default_factory=dict)

    def __call__(self, view: StepView) -> torch.Tensor:
        """(N,) bool."""
        return self.fn(view, **self.params)


@dataclass(frozen=True)
class CriticTerm:
    """A privileged critic input ``fn(view, **params)`` (N, size): what the real robot cannot measure."""

    name: str
    fn: Callable[..., torch.Tensor]
    size: int
    params: Mapping[str, Any] = field(default_factory=dict)

    def __call__(self, view: StepView) -> torch.Tensor:
        """(N, size)."""
        return self.fn(view, **self.params)
