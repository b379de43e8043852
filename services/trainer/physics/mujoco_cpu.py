"""The default backend: MuJoCo C on the CPU through ``mujoco.rollout``.

One call of ``Rollout.rollout`` steps every world (C++ thread pool, GIL released), each with its
own ``MjModel`` copy (domain randomisation) and one ``MjData`` per thread. float64 throughout.
"""

from __future__ import annotations

import mujoco
import numpy as np
from mujoco import rollout

from services.trainer.physics.base import CONTROL_SPEC, PhysicsBackend

__all__ = ["MujocoBackend"]


class MujocoBackend(PhysicsBackend):
    """N worlds stepped by ``mujoco.rollout`` on ``threads`` CPU threads."""

    name = "mujoco"

    def __init__(self, model: mujoco.MjModel, num_envs: int, device: str = "cpu", threads: int = 1) -> None:
        """Copy the model per world and start the thread pool.

        Args:
            model: The compiled scene.
            num_envs: Number of worlds.
            device: Must be ``cpu`` here: MuJoCo C runs on the host (the env's torch tensors may
                still live on a GPU; that is the env's ``device``, not this one's).
            threads: Rollout threads (0/1: the calling thread).
        """
        super().__init__(model, num_envs, "cpu")
        nthread = max(0, threads if threads > 1 else 0)
        self.pool = rollout.Rollout(nthread=nthread)
        self.datas = [mujoco.MjData(model) for _ in range(max(1, nthread))]
        self._nstep = 0
        self._control_steps = np.zeros((0, 0, self.ncontrol))
        self._state_out = np.zeros((0, 0, self.nstate))
        self._sensor_out = np.zeros((0, 0, model.nsensordata))

    def _buffers(self, nstep: int) -> None:
        if nstep != self._nstep:
            n = self.num_envs
            self._control_steps = np.zeros((n, nstep, self.ncontrol))
            self._state_out = np.zeros((n, nstep, self.nstate))
            self._sensor_out = np.zeros((n, nstep, self.base.nsensordata))
            self._nstep = nstep

    def step(self, state: np.ndarray, control: np.ndarray, nstep: int) -> tuple[np.ndarray, np.ndarray]:
        """One ``rollout`` call of ``nstep`` steps (see :meth:`PhysicsBackend.step`)."""
        self._buffers(nstep)
        self._control_steps[:] = control[:, None, :]
        self.pool.rollout(
            self.models,
            self.datas,
            state,
            self._control_steps,
            control_spec=CONTROL_SPEC,
            nstep=nstep,
            state=self._state_out,
            sensordata=self._sensor_out,
            skip_checks=True,
        )
        return self._state_out[:, -1], self._sensor_out[:, -1]

    def close(self) -> None:
        """Stop the rollout thread pool."""
        self.pool.close()
