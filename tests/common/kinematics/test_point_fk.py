"""Point FK: positions, gradient and Jacobian equal the kinematic tree's (autodiff) ones."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from protos import embodiment as emb
from services.common.kinematics.point_fk import point_jacobian, point_positions
from services.common.kinematics.robot import g1_tree
from services.common.kinematics.solver import so3_exp

POINTS = (
    *((f, (0.0, 0.0, 0.0)) for _, f in emb.FEATURE_KEYPOINTS),
    ("left_ankle_roll_link", emb.FOOT_SOLE_POINTS["toe"]),
    ("right_ankle_roll_link", emb.FOOT_SOLE_POINTS["heel"]),
    ("d435_link", (0.1, -0.2, 0.3)),  # a site with an offset in its own (pitched) frame
)


def _reference(root_pos: jax.Array, root_rot: jax.Array, q: jax.Array) -> jax.Array:
    tree = g1_tree()
    pos, rot = jax.vmap(tree.forward_kinematics_mat)(root_pos, root_rot, q)
    idx = [tree.frame_index(f) for f, _ in POINTS]
    off = jnp.asarray([o for _, o in POINTS], jnp.float32)
    return pos[:, idx] + jnp.einsum("nkij,kj->nki", rot[:, idx], off)


def _config(n: int = 16) -> tuple[jax.Array, jax.Array, jax.Array]:
    rng = np.random.default_rng(3)
    q = jnp.asarray(rng.normal(size=(n, emb.NUM_JOINTS)), jnp.float32)
    root_pos = jnp.asarray(rng.normal(size=(n, 3)), jnp.float32)
    root_rot = so3_exp(jnp.asarray(rng.normal(size=(n, 3)), jnp.float32))
    return root_pos, root_rot, q


def test_positions_and_gradient_match_the_tree() -> None:
    root_pos, root_rot, q = _config()
    ref = _reference(root_pos, root_rot, q)
    got = point_positions(g1_tree(), POINTS, root_pos, root_rot, q)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=2e-6)
    target = jnp.asarray(np.random.default_rng(4).normal(size=ref.shape), jnp.float32)

    def loss(f: Callable[..., jax.Array]) -> Callable[..., jax.Array]:
        return lambda *v: jnp.sum((f(*v) - target) ** 2)

    want = jax.grad(loss(_reference), argnums=(0, 1, 2))(root_pos, root_rot, q)
    have = jax.grad(loss(lambda *v: point_positions(g1_tree(), POINTS, *v)), argnums=(0, 1, 2))(
        root_pos, root_rot, q
    )
    for w, h in zip(want, have, strict=True):
        np.testing.assert_allclose(np.asarray(h), np.asarray(w), rtol=1e-5, atol=1e-4)


def test_jacobian_matches_forward_mode_autodiff() -> None:
    root_pos, root_rot, q = _config(8)
    pos, jac = point_jacobian(g1_tree(), POINTS, root_pos, root_rot, q)
    want = jax.vmap(jax.jacfwd(lambda p, R, qq: _reference(p[None], R[None], qq[None])[0], argnums=2))(
        root_pos, root_rot, q
    )
    assert jac.shape == (8, len(POINTS), 3, emb.NUM_JOINTS)
    np.testing.assert_allclose(np.asarray(pos), np.asarray(_reference(root_pos, root_rot, q)), atol=2e-6)
    np.testing.assert_allclose(np.asarray(jac), np.asarray(want), atol=2e-5)
