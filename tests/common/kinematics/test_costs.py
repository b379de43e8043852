"""Kinematic cost terms: the flat-foot cost and its gate."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from protos import embodiment as emb
from services.common.kinematics import costs


def _foot(roll: float, lift: float) -> tuple[jax.Array, jax.Array]:
    """(1, 1, 1, 2, 3) sole (heel, toe) and (1, 1, 1, 2, 3) edge points of one foot rolled about x."""
    c, s = np.cos(roll), np.sin(roll)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    ankle = np.array([0.0, 0.0, 0.037 + lift])
    sole = np.array([ankle + rx @ np.array(p) for p in emb.FOOT_SOLE_POINTS.values()])
    edges = np.array([ankle + rx @ np.array(p) for p in emb.FOOT_EDGE_POINTS.values()])
    return jnp.asarray(sole)[None, None, None], jnp.asarray(edges)[None, None, None]


def test_foot_roll_is_the_sine_of_a_grounded_soles_roll() -> None:
    mask = jnp.ones((1, 1))
    for roll in (0.0, 0.3, -0.2):
        sole, edges = _foot(roll, 0.0)
        assert float(costs.grounded_gate(sole, jnp.zeros((1, 1, 1)), 0.04)[0, 0, 0]) > 0.97  # on the floor
        gate = costs.grounded_gate(sole, jnp.ones((1, 1, 1)), 0.04)
        r = costs.foot_roll(edges, gate, mask, 2.0)
        np.testing.assert_allclose(float(r[0, 0, 0]), 2.0 * np.sin(roll), atol=1e-6)


def test_a_lifted_foot_may_roll_unless_the_source_says_it_is_in_contact() -> None:
    mask = jnp.ones((1, 1))
    sole, edges = _foot(0.3, 0.2)
    free = costs.grounded_gate(sole, jnp.zeros((1, 1, 1)), 0.04)
    assert float(free[0, 0, 0]) < 1e-6
    assert abs(float(costs.foot_roll(edges, free, mask, 1.0)[0, 0, 0])) < 1e-6
    held = costs.grounded_gate(sole, jnp.ones((1, 1, 1)), 0.04)
    assert float(held[0, 0, 0]) == 1.0


def test_the_gate_cannot_be_escaped_by_lifting_the_foot() -> None:
    sole, _ = _foot(0.0, 0.04)
    g = jax.grad(lambda p: jnp.sum(costs.grounded_gate(p, jnp.zeros((1, 1, 1)), 0.04)))(sole)
    assert float(jnp.abs(g).max()) == 0.0
