"""rsl-rl policies as files: a fresh actor for a policy contract, and its TorchScript / ONNX export.

Library code shared by the trainer (``services.trainer.export`` writes trained actors) and the
gateway's benchmark and tests (which need a runnable policy without training one). The contract
— metadata, file names, formats — is ``protos.policy``; this module is the part that needs torch,
rsl-rl and tensordict, so ``protos`` stays importable without them (issue 17).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from protos.policy import POLICY_FILES, PolicyFormat, PolicyMetadata, metadata_path_for

if TYPE_CHECKING:  # pragma: no cover
    import torch

__all__ = ["build_rsl_rl_actor", "export_rsl_rl_actor"]


def build_rsl_rl_actor(
    meta: PolicyMetadata, hidden_dims: Sequence[int] = (256, 128, 128), seed: int = 0
) -> torch.nn.Module:
    """A freshly initialised rsl-rl actor (``rsl_rl.models.MLPModel``, Gaussian head) for ``meta``.

    rsl-rl ≥ 5 replaced ``ActorCritic`` with one ``MLPModel`` per role; this is the actor role.
    """
    import torch
    from rsl_rl.models import MLPModel
    from tensordict import TensorDict

    torch.manual_seed(seed)
    obs = TensorDict({"policy": torch.zeros(1, meta.obs_dim)}, batch_size=[1])
    return MLPModel(
        obs,
        {"actor": ["policy"]},
        "actor",
        meta.action_dim,
        hidden_dims=tuple(hidden_dims),
        activation="elu",
        obs_normalization=True,
        distribution_cfg={"class_name": "GaussianDistribution", "init_std": 1.0},
    )


def export_rsl_rl_actor(
    actor: torch.nn.Module,
    meta: PolicyMetadata,
    out_dir: str | Path,
    formats: Sequence[PolicyFormat] = ("torchscript", "onnx"),
) -> dict[PolicyFormat, Path]:
    """Export an rsl-rl ``MLPModel`` actor as rsl-rl's runner does, with one metadata file per format.

    Args:
        actor: The actor (``as_jit()`` / ``as_onnx()`` give the export wrappers).
        meta: Its metadata; ``format`` and ``policy_file`` are set per exported file.
        out_dir: Directory to write ``policy.pt`` / ``policy.onnx`` and their ``.json``.
        formats: Which formats to write.

    Returns:
        Metadata path by format.
    """
    import torch

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[PolicyFormat, Path] = {}
    for fmt in formats:
        path = out / POLICY_FILES[fmt]
        if fmt == "torchscript":
            torch.jit.script(actor.as_jit().to("cpu")).save(str(path))  # type: ignore[operator]
        else:
            model = actor.as_onnx(verbose=False).to("cpu").eval()  # type: ignore[operator]
            torch.onnx.export(
                model,
                model.get_dummy_inputs(),
                str(path),
                export_params=True,
                opset_version=18,
                external_data=False,  # one self-contained file (weights inline)
                input_names=model.input_names,
                output_names=model.output_names,
            )
        file_meta = meta.model_copy(update={"format": fmt, "policy_file": path.name})
        written[fmt] = file_meta.save(metadata_path_for(path))
    return written
