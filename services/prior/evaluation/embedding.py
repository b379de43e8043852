"""The robot-space text–motion evaluator: a contrastive motion/text embedding trained by the project.

The prior's metrics FID, R-precision, matching score and diversity need a feature extractor.
The paper applies the HumanML3D evaluator of Guo et al. (2022) directly, but that network is
trained on *human* (SMPL) features and its weights are not available offline, so dreamctl trains
its own on the robot-space dataset, in the same spirit:

* **motion encoder**: normalised (N, 263) features → linear → two stride-2 1-D convolutions (Guo's
  "movement encoder" downsamples by 4) → bidirectional GRU over the valid steps (packed, so the
  padding never enters) → MLP → ``embed_dim``, L2-normalised. Padded steps are zeroed after every
  layer, which makes a window's embedding independent of what it is batched with;
* **text encoder**: the frozen MiniLM sentence embedding (``services.prior.model.text_encoder``, 384-dim)
  → MLP → ``embed_dim``, L2-normalised;
* **loss**: symmetric InfoNCE (CLIP) with a learnable temperature (initialised at 0.07). Rows of a
  batch that share a caption are all positives of each other (a multi-positive target), because
  robot-space datasets repeat captions across windows and a one-hot target would push identical
  texts apart. Windows without text are not used for training.

The metrics computed in this embedding space live here too: ``frechet_distance`` (FID),
``r_precision``, ``matching_score`` (MM-Dist) and ``diversity``.

Files (a directory, like ``services.prior.model.checkpoint``; never pickle)::

    config.json          format dreamctl.prior_evaluator/1, architecture, text encoder, training
    model.safetensors    weights
    stats.safetensors    feature mean / std (263,) used to normalise inputs
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F  # noqa: N812
from tqdm import tqdm

from protos.errors import InvalidInput
from protos.motion import FEATURE_DIM, MAX_FRAMES, feature_statistics
from services.common.artifacts import atomic_write_json
from services.prior.model.text_encoder import get_text_encoder
from services.prior.training.data import MotionClip

__all__ = [
    "EVALUATOR_FORMAT",
    "Evaluator",
    "EvaluatorConfig",
    "EvaluatorTrainConfig",
    "MotionTextEncoder",
    "contrastive_loss",
    "diversity",
    "frechet_distance",
    "load_evaluator",
    "matching_score",
    "r_precision",
    "save_evaluator",
    "train_evaluator",
]

log = logging.getLogger(__name__)

EVALUATOR_FORMAT = "dreamctl.prior_evaluator/1"
"""``format`` of an evaluator's ``config.json``."""


@dataclass(frozen=True)
class EvaluatorConfig:
    """Architecture (serialised with every evaluator)."""

    embed_dim: int = 256
    """Shared embedding size (L2-normalised)."""
    hidden_dim: int = 128
    """Width of the convolutions, each GRU direction and the MLPs (128 keeps a CPU step ≈ 0.2 s at
    batch 32 × 120 frames; Guo et al. use 512 for the motion GRU)."""
    num_downsample: int = 2
    """Stride-2 convolutions before the GRU (2: ×4 downsampling, as Guo et al.'s movement encoder)."""
    text_dim: int = 384
    """Sentence-embedding size of the frozen text encoder (MiniLM: 384)."""
    dropout: float = 0.1
    """Dropout after each convolution (training only)."""
    temperature: float = 0.07
    """Initial InfoNCE temperature (CLIP: 0.07)."""
    learn_temperature: bool = True
    """Learn the temperature (its inverse is clamped at 100, as CLIP does)."""

    def to_dict(self) -> dict:
        """JSON-ready view."""
        return asdict(self)


@dataclass(frozen=True)
class EvaluatorTrainConfig:
    """Training options of ``train_evaluator`` (stored in the evaluator's config)."""

    steps: int = 600
    """Optimiser steps (0.07–0.2 s each at batch 32 × 120 frames on one CPU core: 1–2 min)."""
    batch_size: int = 32
    """Windows per batch (drawn with replacement from the windows with text)."""
    lr: float = 3e-4
    """AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    seed: int = 0
    """Seeds initialisation, batches and captions."""
    text_encoder: str = "minilm"
    """Frozen sentence encoder (``services.prior.model.text_encoder``)."""
    threads: int | None = 1
    """torch intra-op threads while training (restored afterwards; None: leave torch's setting). The
    small GRU gains little from more threads, and on a busy 2-core machine two threads ran ≈ 6×
    slower than one (measured)."""


class MotionTextEncoder(nn.Module):
    """Motion and text towers of the evaluator (module doc).

    Attributes:
        config: The architecture.
    """

    def __init__(self, config: EvaluatorConfig) -> None:
        super().__init__()
        self.config = config
        h = config.hidden_dim
        self.motion_in = nn.Linear(FEATURE_DIM, h)
        self.convs = nn.ModuleList(
            nn.Conv1d(h, h, 4, stride=2, padding=1) for _ in range(config.num_downsample)
        )
        self.gru = nn.GRU(h, h, batch_first=True, bidirectional=True)
        self.motion_out = nn.Sequential(
            nn.Linear(2 * h, h), nn.LeakyReLU(0.2), nn.Linear(h, config.embed_dim)
        )
        self.text_mlp = nn.Sequential(
            nn.Linear(config.text_dim, h), nn.LeakyReLU(0.2), nn.Linear(h, config.embed_dim)
        )
        self.drop = nn.Dropout(config.dropout)
        log_scale = torch.tensor(math.log(1.0 / config.temperature))
        self.log_scale = nn.Parameter(log_scale, requires_grad=config.learn_temperature)

    def encode_motion(self, x: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """Embed padded motions.

        Args:
            x: (B, N, 263) normalised features (rows ≥ ``lengths`` are ignored).
            lengths: (B,) valid rows, ≥ 1.

        Returns:
            (B, embed_dim) unit vectors.
        """
        min_len = 2**self.config.num_downsample
        if x.shape[1] < min_len:
            x = F.pad(x, (0, 0, 0, min_len - x.shape[1]))
        L = lengths.to(torch.long).clamp(min=1)
        act = F.leaky_relu
        h = act(self.motion_in(x), 0.2) * (torch.arange(x.shape[1]) < L[:, None])[..., None]
        h = h.transpose(1, 2)  # (B, hidden, N)
        for conv in self.convs:
            h = self.drop(act(conv(h), 0.2))
            L = (L // 2).clamp(min=1)
            h = h * (torch.arange(h.shape[-1]) < L[:, None])[:, None, :]
        packed = nn.utils.rnn.pack_padded_sequence(
            h.transpose(1, 2), L, batch_first=True, enforce_sorted=False
        )
        _, hn = self.gru(packed)  # (2, B, hidden)
        return F.normalize(self.motion_out(torch.cat([hn[0], hn[1]], dim=-1)), dim=-1)

    def encode_text(self, text_emb: torch.Tensor) -> torch.Tensor:
        """(B, text_dim) frozen sentence embeddings → (B, embed_dim) unit vectors."""
        return F.normalize(self.text_mlp(text_emb), dim=-1)

    def logit_scale(self) -> torch.Tensor:
        """1 / temperature, clamped at 100."""
        return self.log_scale.clamp(max=math.log(100.0)).exp()


def contrastive_loss(
    motion: torch.Tensor, text: torch.Tensor, text_ids: torch.Tensor, logit_scale: torch.Tensor
) -> torch.Tensor:
    """Symmetric multi-positive InfoNCE.

    Args:
        motion: (B, D) unit motion embeddings.
        text: (B, D) unit text embeddings.
        text_ids: (B,) caption ids; rows with the same id are positives of each other.
        logit_scale: Scalar 1 / temperature.

    Returns:
        Scalar: mean of the motion→text and text→motion cross-entropies.
    """
    logits = logit_scale * motion @ text.T
    same = (text_ids[:, None] == text_ids[None, :]).to(logits.dtype)
    target = same / same.sum(dim=1, keepdim=True)  # symmetric pattern, so it serves both directions
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


class Evaluator:
    """A trained evaluator: the towers, the feature statistics and the text encoder's name.

    Attributes:
        model: The towers (eval mode).
        mean: (263,) feature mean.
        std: (263,) feature std.
        text_encoder: Name of the frozen sentence encoder.
        meta: Training record (config, data counts, losses).
    """

    def __init__(
        self,
        model: MotionTextEncoder,
        mean: np.ndarray,
        std: np.ndarray,
        text_encoder: str = "minilm",
        meta: dict[str, Any] | None = None,
    ) -> None:
        self.model = model.eval()
        self.mean = torch.as_tensor(mean, dtype=torch.float32)
        self.std = torch.as_tensor(std, dtype=torch.float32)
        self.text_encoder = text_encoder
        self.meta = meta or {}

    def pad(self, features: Sequence[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw clips (N_i, 263) → (B, N, 263) normalised, zero-padded batch and (B,) lengths."""
        lengths = torch.tensor([min(len(f), MAX_FRAMES) for f in features], dtype=torch.long)
        x = torch.zeros(len(features), int(lengths.max()), FEATURE_DIM)
        for i, f in enumerate(features):
            n = int(lengths[i])
            x[i, :n] = (torch.as_tensor(np.asarray(f[:n]), dtype=torch.float32) - self.mean) / self.std
        return x, lengths

    @torch.no_grad()
    def embed_motions(self, features: Sequence[np.ndarray], batch_size: int = 64) -> np.ndarray:
        """Embed raw clips (each (N_i, 263), N_i ≥ 1) → (B, embed_dim) float64 unit vectors."""
        out = [np.zeros((0, self.model.config.embed_dim))]
        for s in range(0, len(features), batch_size):
            x, lengths = self.pad(features[s : s + batch_size])
            out.append(self.model.encode_motion(x, lengths).double().numpy())
        return np.concatenate(out)

    @torch.no_grad()
    def embed_texts(self, texts: Sequence[str]) -> np.ndarray:
        """Embed non-empty captions → (B, embed_dim) float64 unit vectors."""
        if not texts:
            return np.zeros((0, self.model.config.embed_dim))
        emb = get_text_encoder(self.text_encoder)(list(texts))
        return self.model.encode_text(emb).double().numpy()


def train_evaluator(
    clips: Sequence[MotionClip],
    config: EvaluatorTrainConfig | None = None,
    model_config: EvaluatorConfig | None = None,
    progress: bool = True,
) -> tuple[Evaluator, list[float]]:
    """Train an evaluator on raw-feature clips (normalised by their own ``feature_statistics``).

    Args:
        clips: Training windows; those without text are skipped.
        config: Training options.
        model_config: Architecture (``text_dim`` is set from the text encoder).
        progress: Show a progress bar.

    Returns:
        ``(evaluator, losses)``: the trained evaluator and the loss of every step.
    """
    cfg = config or EvaluatorTrainConfig()
    if cfg.steps < 1 or cfg.batch_size < 2:
        raise InvalidInput("--steps", f"need steps ≥ 1 and batch size ≥ 2, got {cfg.steps}, {cfg.batch_size}")
    texted = [c for c in clips if c.texts and len(c.features)]
    if len(texted) < 2:
        raise InvalidInput("dataset", f"the evaluator needs ≥ 2 windows with text, got {len(texted)}")
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    encoder = get_text_encoder(cfg.text_encoder)
    mcfg = EvaluatorConfig(**{**asdict(model_config or EvaluatorConfig()), "text_dim": encoder.dim})
    model = MotionTextEncoder(mcfg)
    mean, std = feature_statistics([c.features for c in clips])
    ev = Evaluator(model, mean, std, cfg.text_encoder)
    captions = sorted({t for c in texted for t in c.texts})
    caption_id = {t: i for i, t in enumerate(captions)}
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    losses: list[float] = []
    model.train()
    t0 = time.perf_counter()
    prev_threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        for _ in tqdm(range(cfg.steps), desc="evaluator train", disable=not progress, unit="step"):
            rows = [texted[int(i)] for i in rng.integers(len(texted), size=cfg.batch_size)]
            texts = [c.texts[int(rng.integers(len(c.texts)))] for c in rows]
            x, lengths = ev.pad([c.features for c in rows])
            ids = torch.tensor([caption_id[t] for t in texts])
            loss = contrastive_loss(
                model.encode_motion(x, lengths), model.encode_text(encoder(texts)), ids, model.logit_scale()
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            losses.append(loss.item())
    finally:
        torch.set_num_threads(prev_threads)
    model.eval()
    k = max(1, min(50, len(losses) // 10))
    d = np.linalg.norm(
        ev.embed_motions([c.features for c in texted])[:, None] - ev.embed_texts(captions)[None], axis=-1
    )
    own = [{caption_id[t] for t in c.texts} for c in texted]
    top1 = float(np.mean([int(np.argmin(row)) in ids for row, ids in zip(d, own, strict=True)]))
    ev.meta = {
        "train": asdict(cfg),
        "windows": len(clips),
        "windows_with_text": len(texted),
        "captions": len(captions),
        "loss_first": float(np.mean(losses[:k])),
        "loss_last": float(np.mean(losses[-k:])),
        "train_retrieval_top1": top1,
        "train_s": time.perf_counter() - t0,
    }
    log.info("evaluator: %d steps, loss %.3f → %.3f", cfg.steps, ev.meta["loss_first"], ev.meta["loss_last"])
    return ev, losses


def save_evaluator(path: Path, evaluator: Evaluator, extra: dict[str, Any] | None = None) -> Path:
    """Write an evaluator directory (module doc); ``config.json`` last."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / ".tmp.safetensors"
    save_file({k: v.contiguous() for k, v in evaluator.model.state_dict().items()}, str(tmp))
    tmp.replace(path / "model.safetensors")
    save_file({"mean": evaluator.mean.contiguous(), "std": evaluator.std.contiguous()}, str(tmp))
    tmp.replace(path / "stats.safetensors")
    config = {
        "format": EVALUATOR_FORMAT,
        "model": evaluator.model.config.to_dict(),
        "text_encoder": evaluator.text_encoder,
        "meta": {**evaluator.meta, **(extra or {})},
    }
    atomic_write_json(path / "config.json", config)
    return path


def load_evaluator(path: Path) -> Evaluator:
    """Read an evaluator directory (``InvalidInput`` naming ``evaluator`` if it is not one)."""
    cfg_path = Path(path) / "config.json"
    if not cfg_path.is_file():
        raise InvalidInput("evaluator", f"{path} is not a prior evaluator (no config.json)")
    cfg = json.loads(cfg_path.read_text())
    if cfg.get("format") != EVALUATOR_FORMAT:
        raise InvalidInput("evaluator", f"{path}: format {cfg.get('format')!r}, expected {EVALUATOR_FORMAT}")
    model = MotionTextEncoder(EvaluatorConfig(**cfg["model"]))
    model.load_state_dict(load_file(str(Path(path) / "model.safetensors")))
    stats = load_file(str(Path(path) / "stats.safetensors"))
    return Evaluator(
        model, stats["mean"].numpy(), stats["std"].numpy(), cfg["text_encoder"], cfg.get("meta", {})
    )


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Fréchet distance between Gaussians fitted to two embedding sets (Heusel et al.; Guo et al.).

    ‖μa − μb‖² + tr(Σa) + tr(Σb) − 2 tr((Σa Σb)^½), with tr((Σa Σb)^½) = Σ √eig(Σa^½ Σb Σa^½):
    the value ``scipy.linalg.sqrtm`` gives for full-rank covariances, but stable for the
    rank-deficient ones of small sample sets (fewer samples than dimensions).

    Args:
        a: (Na, D) embeddings, Na ≥ 2.
        b: (Nb, D) embeddings, Nb ≥ 2.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or len(a) < 2 or len(b) < 2:
        raise ValueError(f"frechet_distance: need (N ≥ 2, D) sets of one D, got {a.shape} and {b.shape}")
    sa, sb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    w, v = np.linalg.eigh(sa)
    root_a = (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T
    m = root_a @ sb @ root_a
    tr_mean = float(np.sqrt(np.clip(np.linalg.eigvalsh(0.5 * (m + m.T)), 0.0, None)).sum())
    diff = a.mean(0) - b.mean(0)
    return max(0.0, float(diff @ diff + np.trace(sa) + np.trace(sb) - 2.0 * tr_mean))


def r_precision(
    motion: np.ndarray,
    text_ids: np.ndarray,
    candidates: np.ndarray,
    pool: int = 32,
    top_k: int = 3,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, int]:
    """Top-k retrieval of each motion's caption among ``pool`` candidates (Guo et al.).

    Args:
        motion: (B, D) motion embeddings.
        text_ids: (B,) index of each motion's caption in ``candidates``.
        candidates: (C, D) embeddings of the distinct captions, C ≥ 2.
        pool: Candidates per motion: the true caption and pool − 1 others drawn at random (fewer
            when C < pool). Distractors are *distinct* captions, so a repeated caption never
            competes with itself.
        top_k: Largest k.
        rng: Draws the distractors.

    Returns:
        ``(hits, size)``: (top_k,) fraction of motions whose caption ranks within the k nearest
        (Euclidean) for k = 1..top_k, and the pool size used (chance level: k / size).
    """
    rng = rng or np.random.default_rng(0)
    C = len(candidates)
    if C < 2 or len(motion) == 0:
        raise ValueError(f"r_precision: need ≥ 1 motion and ≥ 2 captions, got {len(motion)}, {C}")
    size = min(pool, C)
    hits = np.zeros(top_k)
    for m, t in zip(motion, text_ids, strict=True):
        others = rng.choice(np.delete(np.arange(C), int(t)), size - 1, replace=False)
        d = np.linalg.norm(candidates[np.concatenate([[int(t)], others])] - m, axis=-1)
        hits[int((d[1:] < d[0]).sum()) :] += 1.0
    return hits / len(motion), size


def matching_score(motion: np.ndarray, text: np.ndarray) -> float:
    """Mean Euclidean distance between (B, D) motion embeddings and their (B, D) captions' (MM-Dist)."""
    return float(np.linalg.norm(np.asarray(motion) - np.asarray(text), axis=-1).mean())


def diversity(
    embeddings: np.ndarray, pairs: int = 300, rng: np.random.Generator | None = None
) -> float | None:
    """Mean distance between ``pairs`` random pairs of distinct rows of (B, D) embeddings (None if B < 2)."""
    rng = rng or np.random.default_rng(0)
    x = np.asarray(embeddings, np.float64)
    if len(x) < 2:
        return None
    i = rng.integers(len(x), size=pairs)
    j = (i + rng.integers(1, len(x), size=pairs)) % len(x)
    return float(np.linalg.norm(x[i] - x[j], axis=-1).mean())
