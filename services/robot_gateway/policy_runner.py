"""Load an exported policy (TorchScript or ONNX) with its metadata and run it on one observation.

Runtimes: TorchScript through ``torch.jit.load`` (the primary one; one intra-op thread, no
autograd); ONNX through ``onnxruntime`` when it is installed, else through ``onnx``'s pure
numpy ``ReferenceEvaluator`` (~0.1 ms for an rsl-rl MLP, fine at 50 Hz). TorchScript and ONNX
files hold no Python code, so loading one does not execute arbitrary code (no pickle).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from protos.api_gateway import PolicyInfo
from protos.embodiment import G1Embodiment
from protos.errors import InvalidInput
from protos.policy import METADATA_FILES, REFERENCE_FILE, REFERENCE_TERMS, PolicyMetadata, check_against_robot
from protos.reference_motion import ReferenceMotion
from protos.trajectory import RobotTrajectory

__all__ = [
    "LoadedPolicy",
    "OnnxRunner",
    "PolicyRunner",
    "TorchScriptRunner",
    "load_policy",
    "load_reference",
    "resolve_metadata_path",
]

logger = logging.getLogger(__name__)


class PolicyRunner(Protocol):
    """Maps one observation to one action."""

    runtime: str
    """Name of the runtime."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Run on ``obs`` (obs_dim,) float32; returns (action_dim,) float64."""
        ...

    def reset(self) -> None:
        """Reset recurrent state (no-op for MLPs)."""
        ...


class TorchScriptRunner:
    """A TorchScript module ``forward(obs (1, D)) -> (1, A)``."""

    runtime = "torchscript"

    def __init__(self, path: Path) -> None:
        """Load ``path`` on the CPU and switch to inference settings."""
        import torch

        torch.set_num_threads(1)  # a (1, D) MLP is faster single-threaded; leaves cores free
        self._torch = torch
        self._module = torch.jit.load(str(path), map_location="cpu").eval()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Run the module on one observation."""
        with self._torch.no_grad():
            out = self._module(self._torch.from_numpy(obs.reshape(1, -1)))
        return out.numpy().reshape(-1).astype(np.float64)

    def reset(self) -> None:
        """Call the module's ``reset`` if it exports one (rsl-rl's exports do)."""
        if hasattr(self._module, "reset"):
            self._module.reset()


class OnnxRunner:
    """An ONNX graph with one input (obs) and one output (actions)."""

    def __init__(self, path: Path) -> None:
        """Load ``path`` with onnxruntime, or with ``onnx.reference`` when it is missing."""
        try:
            import onnxruntime  # type: ignore[import-not-found]

            options = onnxruntime.SessionOptions()
            options.intra_op_num_threads = 1
            self._session = onnxruntime.InferenceSession(
                str(path), options, providers=["CPUExecutionProvider"]
            )
            self._input = self._session.get_inputs()[0].name
            self.runtime = "onnxruntime"
        except ImportError:
            import onnx
            from onnx.reference import ReferenceEvaluator

            model = onnx.load(str(path))
            self._session = ReferenceEvaluator(model)
            self._input = model.graph.input[0].name
            self.runtime = "onnx-reference"

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Run the graph on one observation."""
        out = self._session.run(None, {self._input: obs.reshape(1, -1).astype(np.float32)})
        return np.asarray(out[0], dtype=np.float64).reshape(-1)

    def reset(self) -> None:
        """No recurrent state."""


@dataclass
class LoadedPolicy:
    """A policy ready to run.

    Attributes:
        meta: Its metadata, checked against the robot.
        runner: The runtime.
        info: Summary for the API.
        reference: The reference motion a reference-tracking policy follows (its
            ``reference.npz``, at the policy's control rate), else None.
    """

    meta: PolicyMetadata
    runner: PolicyRunner
    info: PolicyInfo
    reference: ReferenceMotion | None = None


def load_reference(meta: PolicyMetadata, directory: Path) -> ReferenceMotion | None:
    """The policy's reference motion when its observation has reference terms, else None.

    Raises:
        InvalidInput: Reference terms but no readable ``reference.npz`` beside the policy.
    """
    if not any(t.name in REFERENCE_TERMS for t in meta.observation):
        return None
    path = directory / REFERENCE_FILE
    if not path.is_file():
        raise InvalidInput("reference", f"the policy observes a reference motion but {path} does not exist")
    return ReferenceMotion.from_trajectory(RobotTrajectory.load(path), meta.control_hz)


def resolve_metadata_path(path: Path) -> Path:
    """A metadata file, or the preferred one (:data:`protos.policy.METADATA_FILES`) in a directory.

    Raises:
        InvalidInput: Nothing loadable there.
    """
    if path.is_dir():
        for name in METADATA_FILES.values():
            if (path / name).is_file():
                return path / name
        raise InvalidInput("policy", f"{path} holds none of {list(METADATA_FILES.values())}")
    if not path.is_file():
        raise InvalidInput("policy", f"{path} does not exist")
    return path


def load_policy(path: Path, robot: G1Embodiment, control_hz: float) -> LoadedPolicy:
    """Load and check a policy from its metadata file (or artifact directory).

    Args:
        path: Metadata JSON or a policy artifact directory.
        robot: The robot it will drive; joint order, gains, action space must match.
        control_hz: The gateway's loop rate; must equal the policy's.

    Returns:
        The loaded policy, after one dry run on a zero observation.

    Raises:
        InvalidInput: Bad metadata, a mismatch with the robot, a missing or unloadable file, or
            an output of the wrong shape or with non-finite values.
    """
    meta_path = resolve_metadata_path(path).resolve()
    meta = PolicyMetadata.load(meta_path)
    check_against_robot(meta, robot, control_hz)
    policy_path = meta_path.parent / meta.policy_file
    if not policy_path.is_file():
        raise InvalidInput("metadata.policy_file", f"{policy_path} does not exist")
    reference = load_reference(meta, meta_path.parent)
    runner: PolicyRunner
    try:
        runner = TorchScriptRunner(policy_path) if meta.format == "torchscript" else OnnxRunner(policy_path)
        action = runner(np.zeros(meta.obs_dim, dtype=np.float32))
    except Exception as exc:
        raise InvalidInput("policy_file", f"cannot run {policy_path.name} as {meta.format}: {exc}") from None
    if action.shape != (meta.action_dim,):
        raise InvalidInput(
            "policy_file", f"policy outputs {action.shape[0]} values, metadata says {meta.action_dim}"
        )
    if not np.isfinite(action).all():
        raise InvalidInput("policy_file", "policy outputs NaN or infinity on a zero observation")
    runner.reset()
    digest = hashlib.sha256(policy_path.read_bytes()).hexdigest()
    info = PolicyInfo(
        task=meta.task,
        format=meta.format,
        metadata_path=str(meta_path),
        sha256=digest,
        obs_dim=meta.obs_dim,
        action_dim=meta.action_dim,
        runtime=runner.runtime,
    )
    logger.info("loaded policy %s (%s via %s, sha256 %s)", meta.task, meta_path, runner.runtime, digest[:12])
    return LoadedPolicy(meta=meta, runner=runner, info=info, reference=reference)
