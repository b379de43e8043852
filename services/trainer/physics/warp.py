"""The MuJoCo Warp backend (``mujoco-warp``, as mjlab uses): NVIDIA Warp kernels, GPU or CPU.

- **Model**: ``mujoco_warp.put_model`` once with the fields of :data:`RANDOMIZED_FIELDS` it
  holds allocated per world (``batch_sizes``: a leading dimension of N instead of 1; ``dof_M0``
  is not a Warp model field). :meth:`WarpBackend.sync_models` copies the edited worlds' rows
  into a host mirror that is assigned into those arrays before the next step (their device
  memory stays put, so a captured CUDA graph stays valid).
- **Step**: the host states and controls are assigned into one ``Data`` of N worlds, the solver
  warm start is zeroed (as ``mujoco.rollout`` starts every call), then ``nstep`` calls of
  ``mujoco_warp.step``; on a CUDA device those ``nstep`` steps are captured once as a CUDA graph
  and replayed. float32.
- **Hand-off**: ``wp.to_torch`` shares the outputs with torch without a copy
  (:meth:`WarpBackend.last_torch`); :meth:`WarpBackend.step` returns host arrays for the env's
  NumPy MDP (on a GPU one device-to-host copy per policy step).
- **Compilation**: the first step compiles Warp's kernels (DESIGN.md: ≈ 37 s on this CPU),
  cached afterwards in Warp's kernel cache.

``mujoco-warp`` (and ``warp-lang``) are imported when the backend is built, with an error naming
``backend`` when they are missing.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np

from protos.errors import InvalidInput
from services.trainer.physics.base import RANDOMIZED_FIELDS, PhysicsBackend

__all__ = ["NCONMAX", "NJMAX", "WARP_INSTALL", "WarpBackend", "import_warp"]

WARP_INSTALL = "pip install -c constraints.txt mujoco-warp==4.0.0"
"""How to install the backend (DESIGN.md: 4.0.0 with warp-lang 1.20.1 beside mujoco 4.0.1)."""
NCONMAX = 64
"""Contacts allocated per world. Measured with MuJoCo C over every task (8 randomised envs, 100
steps of random actions σ = 0.6, falls included): at most 16 contacts; Warp's own default for this
scene (48) overflowed nothing, but its constraint default did (below)."""
NJMAX = 256
"""Constraint rows allocated per world: measured at most 95 (same run as :data:`NCONMAX`); Warp's
default for this scene, 64, overflowed (contacts were dropped)."""


def import_warp() -> tuple[Any, Any]:
    """``(warp, mujoco_warp)``, imported and initialised now.

    Raises:
        InvalidInput: (``backend``) ``mujoco-warp`` or ``warp-lang`` is not installed.
    """
    try:
        import warp

        warp.config.log_level = warp.LOG_WARNING  # before mujoco_warp's import initialises it
        import mujoco_warp
    except ImportError as e:
        raise InvalidInput("backend", f"warp needs mujoco-warp ({WARP_INSTALL}): {e}") from e
    warp.init()
    return warp, mujoco_warp


class WarpBackend(PhysicsBackend):
    """N worlds stepped by MuJoCo Warp on one Warp device."""

    name = "warp"

    def __init__(self, model: mujoco.MjModel, num_envs: int, device: str = "cpu") -> None:
        """Put the model on the device with its randomised fields allocated per world.

        Args:
            model: The compiled scene.
            num_envs: Number of worlds.
            device: ``cpu``, ``cuda`` or ``cuda:i``.

        Raises:
            InvalidInput: (``backend``) mujoco-warp missing; (``device``) no such Warp device.
        """
        super().__init__(model, num_envs, device)
        wp, mjw = import_warp()
        self._wp, self._mjw = wp, mjw
        try:
            self._device = wp.get_device(device)
        except (RuntimeError, ValueError) as e:
            raise InvalidInput("device", f"{device}: Warp has no such device ({e})") from e
        spec = {f.name for f in mjw.Model.__dataclass_fields__.values()}
        self._batched = tuple(f for f in RANDOMIZED_FIELDS if f in spec and getattr(model, f).size)
        n = self.num_envs
        with wp.ScopedDevice(self._device):
            self._m = mjw.put_model(model, batch_sizes={f: n for f in self._batched})
            self._d = mjw.make_data(model, nworld=n, nconmax=NCONMAX, njmax=NJMAX)
        # the solver's iteration caps are the model's (scene_mjx.xml: 5 and 8 line-search; MuJoCo C
        # stops there too, without a warning); buffer overflows still warn
        self._m.opt.warn_overflow &= ~(mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS)
        self._shapes = {f: getattr(self._m, f).numpy().shape for f in self._batched}
        self._mirror = {f: np.stack([getattr(m, f) for m in self.models]) for f in self._batched}
        self._dirty = True
        self._graph: Any = None
        self._graph_nstep = 0
        self._stepped = False

    def sync_models(self, ids: np.ndarray) -> None:
        """Copy the host models' randomised fields of worlds ``ids`` into the upload mirror."""
        for f, rows in self._mirror.items():
            for i in np.asarray(ids).reshape(-1):
                rows[int(i)] = getattr(self.models[int(i)], f)
        self._dirty = True

    def _upload(self) -> None:
        if not self._dirty:
            return
        for f, rows in self._mirror.items():
            getattr(self._m, f).assign(rows.reshape(self._shapes[f]).astype(np.float32))
        self._dirty = False

    def _advance(self, nstep: int) -> None:
        wp, mjw = self._wp, self._mjw
        if not self._device.is_cuda:
            for _ in range(nstep):
                mjw.step(self._m, self._d)
            return
        if self._graph is None or self._graph_nstep != nstep:
            mjw.step(self._m, self._d)  # compile the kernels outside the capture
            with wp.ScopedCapture(device=self._device) as capture:
                for _ in range(nstep):
                    mjw.step(self._m, self._d)
            self._graph, self._graph_nstep = capture.graph, nstep
        wp.capture_launch(self._graph)

    def step(self, state: np.ndarray, control: np.ndarray, nstep: int) -> tuple[np.ndarray, np.ndarray]:
        """``nstep`` MuJoCo Warp steps of every world (see :meth:`PhysicsBackend.step`)."""
        m, d, n = self.base, self._d, self.num_envs
        self._upload()
        f32 = np.float32
        nq, nv, na, nu, neq, nmo = m.nq, m.nv, m.na, m.nu, m.neq, m.nmocap
        c = np.cumsum([0, nu, neq, 3 * nmo, 4 * nmo])
        with self._wp.ScopedDevice(self._device):
            d.time.assign(state[:, 0].astype(f32))
            d.qpos.assign(state[:, 1 : 1 + nq].astype(f32))
            d.qvel.assign(state[:, 1 + nq : 1 + nq + nv].astype(f32))
            if na:
                d.act.assign(state[:, 1 + nq + nv : 1 + nq + nv + na].astype(f32))
            d.ctrl.assign(control[:, c[0] : c[1]].astype(f32))
            d.eq_active.assign(control[:, c[1] : c[2]] > 0.5)
            if nmo:
                d.mocap_pos.assign(control[:, c[2] : c[3]].reshape(n, nmo, 3).astype(f32))
                d.mocap_quat.assign(control[:, c[3] : c[4]].reshape(n, nmo, 4).astype(f32))
            d.qacc_warmstart.zero_()
            self._advance(int(nstep))
        self._stepped = True
        s, sensors = self.last_torch()
        return s.cpu().numpy(), sensors.cpu().numpy()

    def last_torch(self) -> tuple[Any, Any]:
        """The last step's outputs as torch tensors on the backend's device.

        Returns:
            (N, nstate) states (time, qpos, qvel, act: one concatenation on the device) and
            (N, nsensordata) sensor values (``wp.to_torch``: Warp's buffer, no copy).

        Raises:
            RuntimeError: No step yet.
        """
        import torch

        if not self._stepped:
            raise RuntimeError("no step yet")
        wp, d = self._wp, self._d
        parts = [wp.to_torch(d.time)[:, None], wp.to_torch(d.qpos), wp.to_torch(d.qvel)]
        if self.base.na:
            parts.append(wp.to_torch(d.act))
        return torch.cat(parts, dim=1), wp.to_torch(d.sensordata)
