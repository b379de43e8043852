"""The physics backend interface of the trainer env: N worlds of one compiled scene.

The env keeps the state of record on the host, as MuJoCo full-physics states
(``mjSTATE_FULLPHYSICS``: time, qpos, qvel, act) and control vectors (:data:`CONTROL_SPEC`:
ctrl, eq_active, mocap poses), and hands both to :meth:`PhysicsBackend.step` once per policy
step. A backend advances every world ``nstep`` physics steps under that control, held constant,
and returns the states and sensor values after the last one. Each call starts from the given
states with a cleared solver warm start, as ``mujoco.rollout`` does (measured: its result does not
depend on the ``MjData``'s prior ``qacc_warmstart``), so what a backend returns depends only on
its inputs and on the model copies.

Domain randomisation edits the host model copies (:attr:`PhysicsBackend.models`, one per world:
friction, masses, centres of mass, box sizes, weld poses); the env then calls
:meth:`PhysicsBackend.sync_models` with the worlds it edited so that a backend holding the
model elsewhere (a device) sees the change. Only the fields in :data:`RANDOMIZED_FIELDS` may
differ between worlds.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from typing import ClassVar

import mujoco
import numpy as np

__all__ = ["CONTROL_SPEC", "RANDOMIZED_FIELDS", "STATE_SPEC", "PhysicsBackend"]

_S = mujoco.mjtState
STATE_SPEC = int(_S.mjSTATE_FULLPHYSICS)
"""The state vector layout: time, qpos, qvel, act (and plugin state, none here)."""
CONTROL_SPEC = int(_S.mjSTATE_CTRL | _S.mjSTATE_EQ_ACTIVE | _S.mjSTATE_MOCAP_POS | _S.mjSTATE_MOCAP_QUAT)
"""The control vector layout: ctrl, eq_active, mocap_pos, mocap_quat."""

RANDOMIZED_FIELDS: tuple[str, ...] = (
    # scale_friction
    "geom_friction",
    "pair_friction",
    # mass and centre-of-mass randomisation, set_box
    "body_mass",
    "body_ipos",
    "body_iquat",
    "body_inertia",
    "geom_size",
    "geom_rbound",
    "geom_aabb",
    # what mj_setConst derives from masses (after set_box)
    "body_subtreemass",
    "body_invweight0",
    "dof_invweight0",
    "tendon_invweight0",
    "dof_M0",
    # hand welds: the relative pose set when a hand grasps
    "eq_data",
)
"""The ``MjModel`` fields the env may set per world (``G1TrackingEnv._set_sizes``,
``_randomize_model``, ``_attach``); ``tests/trainer/test_physics_parity.py`` checks that
randomisation changes no other field."""


class PhysicsBackend(ABC):
    """N worlds of one scene, stepped together.

    Attributes:
        name: The backend's name (``--backend``).
        device: Where the physics runs (``cpu``, ``cuda:i``).
        num_envs: Number of worlds N.
        models: One host ``MjModel`` copy per world (edit, then :meth:`sync_models`).
    """

    name: ClassVar[str]

    def __init__(self, model: mujoco.MjModel, num_envs: int, device: str = "cpu") -> None:
        """Copy ``model`` once per world.

        Args:
            model: The compiled scene (left unchanged).
            num_envs: Number of worlds (> 0).
            device: Where the physics runs.
        """
        self.base = model
        self.num_envs = int(num_envs)
        self.device = device
        self.models = [copy.copy(model) for _ in range(self.num_envs)]
        self.nstate = mujoco.mj_stateSize(model, STATE_SPEC)
        self.ncontrol = mujoco.mj_stateSize(model, CONTROL_SPEC)

    def sync_models(self, ids: np.ndarray) -> None:  # noqa: B027 - a no-op is the host backends' answer
        """Make the backend see the host model edits of worlds ``ids`` (default: nothing to do).

        Args:
            ids: (k,) world indices whose :attr:`models` were edited.
        """

    @abstractmethod
    def step(self, state: np.ndarray, control: np.ndarray, nstep: int) -> tuple[np.ndarray, np.ndarray]:
        """Advance every world ``nstep`` physics steps under constant control.

        Args:
            state: (N, nstate) float64 full-physics states (:data:`STATE_SPEC`).
            control: (N, ncontrol) float64 control vectors (:data:`CONTROL_SPEC`), held for all
                ``nstep`` steps.
            nstep: Physics steps (> 0).

        Returns:
            (N, nstate) states after the last step and (N, nsensordata) the sensor values that
            step computed (MuJoCo evaluates sensors before integrating: one step stale). Arrays
            the backend owns: read or copy them before the next call.
        """

    def close(self) -> None:  # noqa: B027 - nothing to release by default
        """Release threads or device memory."""
