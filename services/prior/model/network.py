"""The robot-space motion prior: an MDM-style transformer encoder with an OmniControl realism branch.

Input frames are 263-dim normalised features (``protos.motion``). The denoiser predicts x0
(paper §III-B). Conditioning: a diffusion-timestep embedding plus a sentence embedding of the text
(dropped to zero with probability ``text_dropout`` in training, for classifier-free guidance),
summed into one token prepended to the sequence, as MDM does.

Realism guidance (OmniControl ≈ ControlNet): a trainable *copy* of the encoder fed with the
frames plus an embedding of the spatial control signal c ∈ R^{N×22×3} and its explicit per-entry
mask; after each copied layer a zero-initialised linear layer maps its output into the main
branch, so an untrained branch changes nothing. Unlike OmniControl's code, the copy is initialised
from the base weights (``ControlledMotionModel.init_control_from_base``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
from torch import nn

from protos.embodiment import NUM_FEATURE_KEYPOINTS
from protos.motion import FEATURE_DIM, MAX_FRAMES

__all__ = ["PRESETS", "ControlledMotionModel", "ModelConfig"]


@dataclass(frozen=True)
class ModelConfig:
    """Architecture (serialised with every checkpoint)."""

    latent_dim: int = 512
    """Transformer width (MDM / OmniControl: 512)."""
    num_layers: int = 8
    """Encoder layers (8)."""
    num_heads: int = 4
    """Attention heads (4)."""
    ff_dim: int = 1024
    """Feed-forward width (1024)."""
    dropout: float = 0.1
    """Dropout inside the transformer (MDM: 0.1)."""
    text_dim: int = 384
    """Sentence-embedding size of the text encoder (all-MiniLM-L6-v2: 384; CLIP ViT-B/32: 512)."""
    text_dropout: float = 0.1
    """Probability of training without text, for classifier-free guidance (paper: 0.1)."""
    max_frames: int = MAX_FRAMES
    """Longest sequence (10 s at 20 fps)."""
    control: bool = True
    """Build the realism-guidance branch."""

    def to_dict(self) -> dict:
        """JSON-ready view."""
        return asdict(self)


PRESETS: dict[str, ModelConfig] = {
    "paper": ModelConfig(),
    "demo": ModelConfig(latent_dim=96, num_layers=3, num_heads=4, ff_dim=192),
    "tiny": ModelConfig(latent_dim=32, num_layers=2, num_heads=2, ff_dim=64, dropout=0.0),
}
"""``paper``: the paper's sizes (for a GPU); ``demo``: trains on the demo data on a 2-core CPU;
``tiny``: tests."""


class _PositionalEncoding(nn.Module):
    def __init__(self, dim: int, max_len: int) -> None:
        super().__init__()
        pos = torch.arange(max_len + 1).unsqueeze(1)
        div = torch.exp(torch.arange(0, dim, 2) * (-math.log(10000.0) / dim))
        pe = torch.zeros(max_len + 1, dim)
        pe[:, 0::2] = torch.sin(pos * div)
        pe[:, 1::2] = torch.cos(pos * div)
        self.register_buffer("pe", pe, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.pe[: x.shape[1]].unsqueeze(0)


class _TimestepEmbedder(nn.Module):
    def __init__(self, dim: int, max_steps: int = 1000) -> None:
        super().__init__()
        self.table = _PositionalEncoding(dim, max_steps)
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.table.pe[t.long()])


def _layers(cfg: ModelConfig) -> nn.ModuleList:
    return nn.ModuleList(
        nn.TransformerEncoderLayer(
            cfg.latent_dim, cfg.num_heads, cfg.ff_dim, cfg.dropout, activation="gelu", batch_first=True
        )
        for _ in range(cfg.num_layers)
    )


class ControlledMotionModel(nn.Module):
    """x0-predicting denoiser with an optional realism-guidance (control) branch.

    Attributes:
        config: The architecture.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        d = config.latent_dim
        self.input_proj = nn.Linear(FEATURE_DIM, d)
        self.output_proj = nn.Linear(d, FEATURE_DIM)
        self.pos = _PositionalEncoding(d, config.max_frames)
        self.time_embed = _TimestepEmbedder(d)
        self.text_proj = nn.Linear(config.text_dim, d)
        self.layers = _layers(config)
        if config.control:
            k = NUM_FEATURE_KEYPOINTS
            self.hint_encoder = nn.Sequential(nn.Linear(k * 4, d), nn.SiLU(), nn.Linear(d, d))
            self.control_input = nn.Linear(FEATURE_DIM, d)
            self.control_layers = _layers(config)
            self.zero_out = nn.ModuleList(nn.Linear(d, d) for _ in range(config.num_layers))
            for lin in self.zero_out:
                nn.init.zeros_(lin.weight)
                nn.init.zeros_(lin.bias)
            self.init_control_from_base()

    @torch.no_grad()
    def init_control_from_base(self) -> None:
        """Copy the main encoder (and input projection) into the control branch (a real ControlNet)."""
        if not self.config.control:
            return
        self.control_layers.load_state_dict(self.layers.state_dict())
        self.control_input.load_state_dict(self.input_proj.state_dict())

    def _cond(self, t: torch.Tensor, text_emb: torch.Tensor, text_keep: torch.Tensor | None) -> torch.Tensor:
        emb = self.text_proj(text_emb)
        if text_keep is not None:
            emb = emb * text_keep[:, None].to(emb.dtype)
        return (self.time_embed(t) + emb)[:, None, :]

    def forward(
        self,
        x: torch.Tensor,
        t: torch.Tensor,
        text_emb: torch.Tensor,
        frame_mask: torch.Tensor,
        text_keep: torch.Tensor | None = None,
        hint: torch.Tensor | None = None,
        hint_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Predict x0.

        Args:
            x: (B, N, 263) noisy normalised features.
            t: (B,) diffusion steps (integers in [0, 1000)).
            text_emb: (B, text_dim) sentence embeddings.
            frame_mask: (B, N) bool, True for real frames.
            text_keep: (B,) 1 to use the text, 0 for the unconditional pass (CFG); None = all 1.
            hint: (B, N, 22, 3) spatial control targets in the start frame, m (zeros where unused).
            hint_mask: (B, N, 22) bool, True where a target is given. None disables control.

        Returns:
            (B, N, 263) predicted clean normalised features.
        """
        B, N, _ = x.shape
        cond = self._cond(t, text_emb, text_keep)
        pad = torch.cat([torch.zeros(B, 1, dtype=torch.bool, device=x.device), ~frame_mask], dim=1)
        h = self.pos(torch.cat([cond, self.input_proj(x)], dim=1))
        residuals: list[torch.Tensor] | None = None
        if self.config.control and hint is not None and hint_mask is not None:
            m = hint_mask.to(x.dtype)
            hint_in = torch.cat([hint * m[..., None], m[..., None]], dim=-1).reshape(B, N, -1)
            c = self.control_input(x) + self.hint_encoder(hint_in)
            c = self.pos(torch.cat([cond, c], dim=1))
            residuals = []
            for layer, zero in zip(self.control_layers, self.zero_out, strict=True):
                c = layer(c, src_key_padding_mask=pad)
                residuals.append(zero(c))
        for i, layer in enumerate(self.layers):
            h = layer(h, src_key_padding_mask=pad)
            if residuals is not None:
                h = h + residuals[i]
        return self.output_proj(h[:, 1:])

    def control_parameters(self) -> list[nn.Parameter]:
        """Parameters of the realism branch (hint encoder, copy, zero layers)."""
        if not self.config.control:
            return []
        mods = [self.hint_encoder, self.control_input, self.control_layers, self.zero_out]
        return [p for m in mods for p in m.parameters()]
