"""Prior checkpoints: safetensors + JSON, never pickle.

Layout of a checkpoint directory::

    config.json          model, schedule and text-encoder configs, training options, step
    model.safetensors    model weights
    ema.safetensors      EMA weights (optional; used for sampling when present)
    stats.safetensors    feature mean / std (263,)
    optim.safetensors    AdamW state tensors, with optim.json (param groups, step counters)

An MDM checkpoint (``model*.pt``) can initialise the base branch: ``load_mdm_weights`` reads it with
``torch.load(weights_only=True)`` and maps MDM's keys (``input_process.poseEmbedding`` →
``input_proj``, ``output_process.poseFinal`` → ``output_proj``, ``seqTransEncoder.layers.i`` →
``layers.i``, ``embed_timestep.time_embed`` → ``time_embed.mlp``); MDM's CLIP text projection
(``embed_text``) is loaded only when the text encoder is CLIP (512-dim).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from protos.errors import InvalidInput
from services.common.artifacts import atomic_write_json
from services.prior.model.network import ControlledMotionModel, ModelConfig
from services.prior.model.schedule import ScheduleConfig

__all__ = ["Checkpoint", "load_checkpoint", "load_mdm_weights", "save_checkpoint"]


@dataclass
class Checkpoint:
    """A loaded checkpoint."""

    model: ControlledMotionModel
    mean: torch.Tensor
    std: torch.Tensor
    schedule: ScheduleConfig
    text_encoder: str
    step: int
    extra: dict[str, Any]
    ema: dict[str, torch.Tensor] | None = None
    optim_state: dict[str, Any] | None = None


def _flatten_optim(state: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for idx, st in state["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{idx}.{k}"] = v.contiguous()
            else:
                scalars[f"{idx}.{k}"] = v
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _unflatten_optim(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for key, v in list(tensors.items()) + list(meta["scalars"].items()):
        idx, k = key.split(".", 1)
        state.setdefault(int(idx), {})[k] = v
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(
    path: Path,
    model: ControlledMotionModel,
    mean: torch.Tensor,
    std: torch.Tensor,
    schedule: ScheduleConfig,
    text_encoder: str,
    step: int,
    extra: dict[str, Any] | None = None,
    ema: dict[str, torch.Tensor] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
) -> Path:
    """Write a checkpoint directory (files written atomically one by one, config last).

    Tensors are written from the CPU whatever device they train on, and ``load_checkpoint`` reads
    them onto the CPU: a checkpoint moves between devices (callers ``.to(device)``).
    """
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / ".tmp.safetensors"

    def host(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu().contiguous() for k, v in tensors.items()}

    save_file(host(model.state_dict()), str(tmp))
    tmp.replace(path / "model.safetensors")
    save_file(host({"mean": mean.float(), "std": std.float()}), str(tmp))
    tmp.replace(path / "stats.safetensors")
    if ema is not None:
        save_file(host(ema), str(tmp))
        tmp.replace(path / "ema.safetensors")
    if optimizer is not None:
        tensors, meta = _flatten_optim(optimizer.state_dict())
        save_file(host(tensors), str(tmp))
        tmp.replace(path / "optim.safetensors")
        atomic_write_json(path / "optim.json", meta)
    config = {
        "format": "dreamctl.prior_checkpoint/1",
        "model": model.config.to_dict(),
        "schedule": schedule.to_dict(),
        "text_encoder": text_encoder,
        "step": step,
        "extra": extra or {},
    }
    atomic_write_json(path / "config.json", config)
    return path


def load_checkpoint(path: Path, with_optimizer: bool = False) -> Checkpoint:
    """Read a checkpoint directory (``InvalidInput`` naming ``checkpoint`` if it is not one)."""
    cfg_path = Path(path) / "config.json"
    if not cfg_path.is_file():
        raise InvalidInput("checkpoint", f"{path} is not a prior checkpoint (no config.json)")
    cfg = json.loads(cfg_path.read_text())
    if cfg.get("format") != "dreamctl.prior_checkpoint/1":
        raise InvalidInput("checkpoint", f"{path}: unknown checkpoint format {cfg.get('format')!r}")
    model = ControlledMotionModel(ModelConfig(**cfg["model"]))
    model.load_state_dict(load_file(str(Path(path) / "model.safetensors")))
    stats = load_file(str(Path(path) / "stats.safetensors"))
    ema_file = Path(path) / "ema.safetensors"
    optim = None
    if with_optimizer and (Path(path) / "optim.safetensors").is_file():
        optim = _unflatten_optim(
            load_file(str(Path(path) / "optim.safetensors")),
            json.loads((Path(path) / "optim.json").read_text()),
        )
    return Checkpoint(
        model=model,
        mean=stats["mean"],
        std=stats["std"],
        schedule=ScheduleConfig(**cfg["schedule"]),
        text_encoder=cfg["text_encoder"],
        step=int(cfg["step"]),
        extra=cfg.get("extra", {}),
        ema=load_file(str(ema_file)) if ema_file.is_file() else None,
        optim_state=optim,
    )


_MDM_KEYS = (
    ("input_process.poseEmbedding.", "input_proj."),
    ("output_process.poseFinal.", "output_proj."),
    ("seqTransEncoder.layers.", "layers."),
    ("embed_timestep.time_embed.0.", "time_embed.mlp.0."),
    ("embed_timestep.time_embed.2.", "time_embed.mlp.2."),
    ("embed_text.", "text_proj."),
)


def load_mdm_weights(model: ControlledMotionModel, path: Path) -> list[str]:
    """Initialise the base branch from an MDM checkpoint; returns the keys that were loaded."""
    raw = torch.load(str(path), map_location="cpu", weights_only=True)
    state = raw.get("model", raw) if isinstance(raw, dict) else raw
    own = model.state_dict()
    loaded = {}
    for key, value in state.items():
        for src, dst in _MDM_KEYS:
            if key.startswith(src):
                new = dst + key[len(src) :]
                if new in own and own[new].shape == value.shape:
                    loaded[new] = value
    if not loaded:
        raise InvalidInput("init_from", f"{path}: no MDM weights matched this model's shapes")
    model.load_state_dict(loaded, strict=False)
    model.init_control_from_base()
    return sorted(loaded)
