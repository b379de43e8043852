"""Physics backends of the trainer env (``--backend``, ``--device``).

- ``mujoco`` (default): MuJoCo C through ``mujoco.rollout`` on CPU threads
  (:mod:`~services.trainer.physics.mujoco_cpu`).
- ``mjx``: MuJoCo's JAX port on a JAX device, CPU or GPU (:mod:`~services.trainer.physics.mjx`).
- ``warp``: MuJoCo Warp on a Warp device, CPU or GPU (:mod:`~services.trainer.physics.warp`).

The device names where the torch tensors the env hands out (and PPO) live, and for ``mjx`` where
the physics runs: ``cpu``, ``cuda`` or ``cuda:i``. :func:`check_backend` refuses a combination
this installation cannot run, naming the field, before anything is built.
"""

from __future__ import annotations

import importlib.util
import re
from typing import TYPE_CHECKING, get_args

from protos.api_trainer import DEVICE_PATTERN
from protos.api_trainer import PhysicsBackendName as BackendName
from protos.errors import InvalidInput
from services.trainer.physics.base import CONTROL_SPEC, RANDOMIZED_FIELDS, STATE_SPEC, PhysicsBackend

if TYPE_CHECKING:  # pragma: no cover
    import mujoco

__all__ = [
    "BACKENDS",
    "CONTROL_SPEC",
    "DEVICE_PATTERN",
    "RANDOMIZED_FIELDS",
    "STATE_SPEC",
    "BackendName",
    "PhysicsBackend",
    "check_backend",
    "make_backend",
]

BACKENDS: tuple[str, ...] = get_args(BackendName)
"""The backends, default first (``protos.api_trainer.PhysicsBackendName``)."""


def check_backend(backend: str, device: str) -> None:
    """Refuse a backend/device combination this installation cannot run (cheap: no JAX import).

    Args:
        backend: One of :data:`BACKENDS`.
        device: ``cpu``, ``cuda`` or ``cuda:i``.

    Raises:
        InvalidInput: (``backend``) unknown or not installed; (``device``) malformed, or CUDA
            asked of a torch without CUDA (or without that GPU).
    """
    if backend not in BACKENDS:
        raise InvalidInput("backend", f"unknown backend {backend!r} (known: {', '.join(BACKENDS)})")
    if not re.match(DEVICE_PATTERN, device):
        raise InvalidInput("device", f"unknown device {device!r} (cpu, cuda or cuda:<index>)")
    if backend == "mjx" and importlib.util.find_spec("mujoco.mjx") is None:
        from services.trainer.physics.mjx import MJX_INSTALL

        raise InvalidInput("backend", f"mjx: mujoco-mjx is not installed ({MJX_INSTALL})")
    if backend == "warp" and importlib.util.find_spec("mujoco_warp") is None:
        from services.trainer.physics.warp import WARP_INSTALL

        raise InvalidInput("backend", f"warp: mujoco-warp is not installed ({WARP_INSTALL})")
    if device.startswith("cuda"):
        from services.common.devices import torch_device

        torch_device(device, "device")  # the one check that the machine has that GPU


def make_backend(
    backend: str, model: mujoco.MjModel, num_envs: int, device: str = "cpu", threads: int = 1
) -> PhysicsBackend:
    """Build backend ``backend`` for ``num_envs`` worlds of ``model``.

    Args:
        backend: One of :data:`BACKENDS`.
        model: The compiled scene.
        num_envs: Number of worlds.
        device: Where torch (and, for ``mjx``, the physics) runs.
        threads: CPU threads of the ``mujoco`` backend.

    Raises:
        InvalidInput: See :func:`check_backend`.
    """
    check_backend(backend, device)
    if backend == "mjx":
        from services.trainer.physics.mjx import MjxBackend

        return MjxBackend(model, num_envs, device)
    if backend == "warp":
        from services.trainer.physics.warp import WarpBackend

        return WarpBackend(model, num_envs, device)
    from services.trainer.physics.mujoco_cpu import MujocoBackend

    return MujocoBackend(model, num_envs, device, threads)
