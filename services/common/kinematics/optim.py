"""The one projected-Adam loop every trajectory optimisation of the G1 runs (issue 17).

Retargeting and F_post (``solver.solve``) and the prior's post-optimisation
(``services.prior.tasks.post_optimize``) minimise different costs over the same kind of variables — joint
angles, root position, root rotation vector (and a scale) for B clips × L frames — with the same
method: Adam with a cosine-decayed step, every step projected onto the joint limit box with the
locked waist held at zero. This module is that method, once; the callers only supply a loss.

- :func:`joint_box`: the limit box and the waist-lock mask (27-DoF mode, paper §III-C).
- :func:`project_joints`: one projection onto it.
- :func:`projected_adam`: the loop, a ``jax.lax.scan`` (call it inside the caller's ``jax.jit``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import jax
import jax.numpy as jnp
import numpy as np

from protos import embodiment

__all__ = ["AdamSchedule", "joint_box", "project_joints", "projected_adam"]

V = TypeVar("V")


@dataclass(frozen=True)
class AdamSchedule:
    """Static settings of :func:`projected_adam` (hashable: part of a caller's compilation key)."""

    iterations: int
    """Steps that move the variables."""
    final_lr_fraction: float = 0.05
    """The step decays on a cosine from 1 to this fraction of each variable's step size."""
    measure_final: bool = False
    """Run one more evaluation after the last step (it does not move the variables), so that the
    loss and auxiliary outputs of the result come out of the same loop."""
    beta1: float = 0.9
    """Adam's first-moment decay."""
    beta2: float = 0.999
    """Adam's second-moment decay."""
    eps: float = 1e-8
    """Adam's denominator floor."""


def joint_box(
    lock_waist: bool, dtype: Any, limit_factor: float = 1.0
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The G1 joint limit box and the waist-lock mask.

    Args:
        lock_waist: 27-DoF mode: the mask is 0 on waist roll and pitch (held at 0 rad).
        dtype: Array dtype.
        limit_factor: The box is this centred fraction of each joint's range
            (``G1Embodiment.soft_bounds``; 1.0: the MJCF limits).

    Returns:
        ``(lower, upper, lock)``, each (29,): limits in rad and 1/0 per joint.
    """
    g = embodiment.g1()
    lower, upper = g.soft_bounds(limit_factor)
    lock = np.ones(embodiment.NUM_JOINTS)
    if lock_waist:
        for name in embodiment.LOCKED_WAIST_JOINTS:
            lock[embodiment.JOINT_NAMES.index(name)] = 0.0
    return jnp.asarray(lower, dtype), jnp.asarray(upper, dtype), jnp.asarray(lock, dtype)


def project_joints(q: jax.Array, lower: jax.Array, upper: jax.Array, lock: jax.Array) -> jax.Array:
    """``q`` clipped to ``[lower, upper]`` with locked joints set to 0."""
    return jnp.clip(q, lower, upper) * lock


def projected_adam(
    loss_fn: Callable[[V], tuple[jax.Array, Any]],
    init: V,
    step_sizes: V,
    project: Callable[[V], V],
    schedule: AdamSchedule,
) -> tuple[V, jax.Array, Any]:
    """Minimise ``loss_fn`` by Adam with a cosine-decayed step, projecting after every step.

    Args:
        loss_fn: ``v -> (loss, aux)``; ``aux`` is any pytree (or None), stacked per step.
        init: The variables (a pytree of arrays); projected before the first step.
        step_sizes: The same pytree of scalar step sizes (0 freezes a variable).
        project: Feasibility projection applied after each step.
        schedule: Iterations and Adam constants.

    Returns:
        ``(final, losses, aux)``: the projected result, the loss at each evaluation
        (``iterations`` values, one more with ``measure_final``) and ``aux`` stacked alike.
    """
    n = schedule.iterations
    b1, b2, eps = schedule.beta1, schedule.beta2, schedule.eps
    start = project(init)
    dtype = jax.tree.leaves(start)[0].dtype

    def step(carry: tuple, i: jax.Array) -> tuple[tuple, tuple]:
        v, m, s = carry
        (loss, aux), grad = jax.value_and_grad(loss_fn, has_aux=True)(v)
        m = jax.tree.map(lambda a, g: b1 * a + (1 - b1) * g, m, grad)
        s = jax.tree.map(lambda a, g: b2 * a + (1 - b2) * g * g, s, grad)
        t = i + 1.0
        frac = schedule.final_lr_fraction + (1 - schedule.final_lr_fraction) * 0.5 * (
            1 + jnp.cos(math.pi * i / n)
        )
        corr = jnp.sqrt(1 - b2**t) / (1 - b1**t)
        live = (i < n).astype(dtype)  # with measure_final the last evaluation does not move
        v = jax.tree.map(
            lambda x, mm, ss, lr: x - live * frac * lr * corr * mm / (jnp.sqrt(ss) + eps), v, m, s, step_sizes
        )
        return (project(v), m, s), (loss, aux)

    zeros = jax.tree.map(jnp.zeros_like, start)
    steps = n + 1 if schedule.measure_final else n
    (final, _, _), (losses, aux) = jax.lax.scan(step, (start, zeros, zeros), jnp.arange(steps))
    return final, losses, aux
