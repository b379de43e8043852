"""The MJX backend: MuJoCo's JAX port (``mujoco-mjx``), for GPUs (runs on the CPU too).

- **Model**: ``mjx.put_model`` of the scene once; the fields of :data:`RANDOMIZED_FIELDS` are
  held batched, (N, ...) per field, and substituted into the model per world inside ``vmap``
  (``Model.tree_replace``). The host model copies stay the source of truth: the env edits them
  and :meth:`MjxBackend.sync_models` copies the edited worlds' rows into a host mirror, uploaded
  before the next step (masked rows; one transfer per step at most).
- **Step**: ``jax.jit(jax.vmap(...))`` over worlds of a ``jax.lax.scan`` of ``mjx.step`` over
  the decimation loop (on the CPU device ``jax.lax.map`` instead of ``vmap``, below). Every call
  starts each world from ``mjx.make_data`` with the given state and control (zero warm start, as
  ``mujoco.rollout`` does), so it computes what the MuJoCo backend computes, in float32
  (``jax_enable_x64`` off) and with MJX's collision and solver code.
- **Hand-off**: the outputs go to torch through DLPack (``torch.from_dlpack``; no copy on the
  same device: :meth:`MjxBackend.last_torch`). The env's MDP reads NumPy on the host, so
  :meth:`MjxBackend.step` returns host arrays (``np.asarray``): on the CPU device a view of the
  same buffer, on a GPU one device-to-host copy of (N, nstate + nsensordata) floats per step.
- **Worlds on the CPU device are mapped, not vmapped** (``jax.lax.map``): on this 2-core VM a
  64-world vmapped step deadlocked after a few steps, every thread parked (gdb: both XLA pool
  threads inside jaxlib's batched LAPACK Cholesky of MJX's Newton solver, ``ParallelBatchMap``,
  each waiting for sub-tasks queued behind the other; XLA flags did not help). Mapped, each
  world's Cholesky is unbatched. A GPU (cuSOLVER) takes the vmapped batch.
- **Compilation**: the first step of a scene compiles for tens of seconds (DESIGN.md: ≈ 18 s
  for the bare G1 scene on this CPU). Unless the user configured one, JAX's persistent
  compilation cache is pointed at ``$DREAMCTL_HOME/cache/jax`` so that a second process with the
  same scene and world count loads it instead.

``mujoco-mjx`` and JAX are imported when the backend is built, with an error naming
``backend`` when they are missing.
"""

from __future__ import annotations

import functools
import logging
import os
from typing import Any

import mujoco
import numpy as np

from protos.errors import InvalidInput
from services.trainer.physics.base import RANDOMIZED_FIELDS, PhysicsBackend

__all__ = ["MJX_INSTALL", "MjxBackend", "import_mjx", "jax_device"]

logger = logging.getLogger(__name__)

MJX_INSTALL = "pip install -c constraints.txt mujoco-mjx==3.17.0"
"""How to install the backend (the version DESIGN.md checked beside mujoco 4.0.1, jax 0.10.2)."""


def import_mjx() -> tuple[Any, Any]:
    """``(jax, mujoco.mjx)``, imported now.

    Raises:
        InvalidInput: (``backend``) ``mujoco-mjx`` or JAX is not installed.
    """
    try:
        import jax
        from mujoco import mjx
    except ImportError as e:
        raise InvalidInput("backend", f"mjx needs mujoco-mjx and jax ({MJX_INSTALL}): {e}") from e
    return jax, mjx


def jax_device(device: str) -> Any:
    """The JAX device of a device string ``cpu``, ``cuda`` or ``cuda:i``.

    Raises:
        InvalidInput: (``device``) JAX has no such device.
    """
    jax, _ = import_mjx()
    kind, _, index = device.partition(":")
    platform = "cpu" if kind == "cpu" else "gpu"
    try:
        devices = jax.devices(platform)
    except RuntimeError as e:
        raise InvalidInput("device", f"{device}: JAX has no {platform} backend ({e})") from e
    i = int(index or 0)
    if not 0 <= i < len(devices):
        raise InvalidInput("device", f"{device}: JAX sees {len(devices)} {platform} device(s)")
    return devices[i]


def _default_cache(jax: Any) -> None:
    if jax.config.jax_compilation_cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return
    from services.common.demo_data import dreamctl_home

    path = dreamctl_home() / "cache" / "jax"
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    logger.info("JAX compilation cache: %s", path)


@functools.cache
def _advance_fn(mapped: bool) -> Any:
    """The jitted policy step of every world (built once per process: its trace cache is shared).

    Args:
        mapped: Loop over the worlds with ``jax.lax.map`` (the CPU device) instead of ``vmap``.
    """
    jax, mjx = import_mjx()
    jnp = jax.numpy

    def world(model: Any, fields: dict, data0: Any, state: Any, control: Any, nstep: int) -> tuple:
        m = model.tree_replace(fields)
        nq, nv, na, nu, neq, nmocap = m.nq, m.nv, m.na, m.nu, m.neq, m.nmocap
        c = np.cumsum([0, nu, neq, 3 * nmocap, 4 * nmocap])
        d = data0.replace(
            time=state[0],
            qpos=state[1 : 1 + nq],
            qvel=state[1 + nq : 1 + nq + nv],
            act=state[1 + nq + nv : 1 + nq + nv + na],
            ctrl=control[c[0] : c[1]],
            eq_active=(control[c[1] : c[2]] > 0.5).astype(data0.eq_active.dtype),
            mocap_pos=control[c[2] : c[3]].reshape(nmocap, 3),
            mocap_quat=control[c[3] : c[4]].reshape(nmocap, 4),
        )

        def body(d: Any, _: None) -> tuple[Any, None]:
            return mjx.step(m, d), None

        d, _ = jax.lax.scan(body, d, None, length=nstep)
        out = jnp.concatenate([d.time[None], d.qpos, d.qvel, d.act])
        return out, d.sensordata

    def worlds(model: Any, fields: dict, data0: Any, state: Any, control: Any, nstep: int) -> tuple:
        if mapped:
            return jax.lax.map(
                lambda x: world(model, x[0], data0, x[1], x[2], nstep), (fields, state, control)
            )
        return jax.vmap(world, in_axes=(None, 0, None, 0, 0, None))(
            model, fields, data0, state, control, nstep
        )

    return jax.jit(worlds, static_argnums=5)


class MjxBackend(PhysicsBackend):
    """N worlds stepped by MJX on one JAX device."""

    name = "mjx"

    def __init__(self, model: mujoco.MjModel, num_envs: int, device: str = "cpu") -> None:
        """Put the model on the device with its randomised fields batched per world.

        Args:
            model: The compiled scene.
            num_envs: Number of worlds.
            device: ``cpu``, ``cuda`` or ``cuda:i``.

        Raises:
            InvalidInput: (``backend``) mujoco-mjx missing; (``device``) no such JAX device.
        """
        super().__init__(model, num_envs, device)
        jax, mjx = import_mjx()
        self._jax = jax
        self._jdev = jax_device(device)
        _default_cache(jax)
        self._mx = mjx.put_model(model, device=self._jdev, impl="jax")
        self._data0 = mjx.make_data(model, device=self._jdev, impl="jax")
        self._dtype = np.dtype(self._data0.qpos.dtype)
        self._mirror = {
            f: np.stack([getattr(m, f) for m in self.models]).astype(np.dtype(getattr(self._mx, f).dtype))
            for f in RANDOMIZED_FIELDS
        }
        self._fields: dict[str, Any] = {}
        self._dirty = True
        self._last: tuple[Any, Any] | None = None

    def sync_models(self, ids: np.ndarray) -> None:
        """Copy the host models' randomised fields of worlds ``ids`` into the upload mirror."""
        for f, rows in self._mirror.items():
            for i in np.asarray(ids).reshape(-1):
                rows[int(i)] = getattr(self.models[int(i)], f)
        self._dirty = True

    def _upload(self) -> None:
        if self._dirty:
            put = functools.partial(self._jax.device_put, device=self._jdev)
            self._fields = {f: put(rows) for f, rows in self._mirror.items()}
            self._dirty = False

    def step(self, state: np.ndarray, control: np.ndarray, nstep: int) -> tuple[np.ndarray, np.ndarray]:
        """One jitted call of ``nstep`` MJX steps of every world (see :meth:`PhysicsBackend.step`)."""
        self._upload()
        put = functools.partial(self._jax.device_put, device=self._jdev)
        out = _advance_fn(self._jdev.platform == "cpu")(
            self._mx,
            self._fields,
            self._data0,
            put(state.astype(self._dtype)),
            put(control.astype(self._dtype)),
            int(nstep),
        )
        self._last = out
        # to the host for the env's NumPy MDP: a view of the buffer on the CPU device
        return np.asarray(out[0]), np.asarray(out[1])

    def last_torch(self) -> tuple[Any, Any]:
        """The last step's outputs as torch tensors on the backend's device (DLPack, no copy).

        Returns:
            (N, nstate) states and (N, nsensordata) sensor values, sharing JAX's buffers.

        Raises:
            RuntimeError: No step yet.
        """
        import torch

        if self._last is None:
            raise RuntimeError("no step yet")
        return torch.from_dlpack(self._last[0]), torch.from_dlpack(self._last[1])
