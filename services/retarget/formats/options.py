"""Options of the ingest formats: one typed, serialisable model every reader takes.

Each field names the formats that read it; a format ignores the fields that do not apply to it,
except ``up_axis``, which is refused where a format's frame is fixed (see ``docs/datasets.md``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from protos.errors import InvalidInput
from services.retarget.texts import TextOptions

__all__ = ["FloorRule", "FormatOptions", "UpAxis", "XsensFitConfig"]

UpAxis = Literal["y", "z"]
FloorRule = Literal["lowest_foot", "file"]

_OPTIONS = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
"""Options come from API bodies: immutable, no unknown fields, every float finite."""
MAX_FPS = 10_000.0
"""Highest accepted frame rate, Hz (optical mocap records at most a few kHz; Xsens at 240 Hz)."""
MAX_WEIGHT = 1e6
"""Upper bound of the fit's weights and priors (relative weights; larger ones are typing mistakes)."""


class XsensFitConfig(BaseModel):
    """The Xsens → SMPL fit (paper Eq. 2) and its confidence weights ``w``.

    The paper gives no numbers; these are ours. Weights are per SMPL joint (``protos.human``
    names); joints not listed get ``default_weight``.
    """

    model_config = _OPTIONS

    weights: dict[str, Annotated[float, Field(ge=0.0, le=MAX_WEIGHT)]] = Field(
        default_factory=lambda: {
            "left_wrist": 2.0,
            "right_wrist": 2.0,
            "left_knee": 2.0,
            "right_knee": 2.0,
            "left_ankle": 2.0,
            "right_ankle": 2.0,
            "left_elbow": 1.5,
            "right_elbow": 1.5,
            "left_shoulder": 1.0,
            "right_shoulder": 1.0,
            "left_foot": 1.0,
            "right_foot": 1.0,
            "head": 1.0,
            "pelvis": 0.5,
            "left_hip": 0.5,
            "right_hip": 0.5,
            "neck": 0.5,
        }
    )
    """Confidence weight per SMPL joint: high on wrists, knees, ankles (paper §III-A: reliable);
    low on pelvis and hips, whose Xsens definition differs most from SMPL's."""
    default_weight: float = Field(default=0.3, ge=0.0, le=MAX_WEIGHT)
    """Weight of joints absent from ``weights`` (spine, collars)."""
    num_betas: int = Field(default=10, ge=0, le=16)
    """Shape coefficients fitted once per clip (0 = the paper's Eq. 2 exactly: pose and root only,
    mean shape). Fitting shape lets SMPL's limbs reach the subject's keypoints."""
    beta_prior: float = Field(default=1e-4, ge=0.0, le=MAX_WEIGHT)
    """Weight of ``||betas||²`` against the squared distance errors, m² (keeps the shape near the
    mean where distances say little)."""
    pose_prior: float = Field(default=1e-6, ge=0.0, le=MAX_WEIGHT)
    """Weight of ``||θ||²`` (picks zero twist where positions do not determine it)."""
    fit_fps: float | None = Field(default=30.0, gt=0.0, le=MAX_FPS)
    """Observations are resampled to this rate before fitting (Xsens records 240 Hz; the prior
    runs at 20 fps). None fits every frame."""
    chunk_frames: int = Field(default=64, ge=1)
    """Frames per pose-fitting batch (a fixed size: one compilation per configuration)."""
    adam_steps: int = Field(default=0, ge=0)
    """Adam iterations per batch before Gauss-Newton. 0 by default: the bone-aligned initial
    guess is already close, and Levenberg-Marquardt converges from it in a few steps (sub-mm on
    exact data); raise it for inputs far from any SMPL pose."""
    adam_lr: float = Field(default=0.01, gt=0.0, le=10.0)
    """Adam step size (cosine-decayed to a tenth), rad (pose) / m (translation)."""
    gn_steps: int = Field(default=20, ge=0)
    """Levenberg-Marquardt (damped Gauss-Newton) iterations per frame."""


class FormatOptions(BaseModel):
    """Options for ``read_clips``; frozen, JSON-serialisable (job payloads carry it).

    Build from untrusted input with ``FormatOptions.parse`` (raises ``InvalidInput``).
    """

    model_config = _OPTIONS

    body_model: Path | None = None
    """SMPL-H / SMPL-X body model ``.npz`` (keys ``v_template``, ``shapedirs``, ``J_regressor``,
    ``kintree_table``), supplied by the user under the model's licence. amass, xsens."""
    joint_map: dict[str, str] | None = None
    """Source joint/segment name → canonical name (``protos.human``), replacing the format's
    default map. bvh, xsens."""
    texts: TextOptions = Field(default_factory=TextOptions)
    """Sidecar texts and keyword retrieval (``services.retarget.texts``). All human formats."""
    fps: float | None = Field(default=None, gt=0.0, le=MAX_FPS)
    """Frame rate override, Hz, for files whose rate is missing or wrong. All formats (g1: only
    where the file stores none, e.g. OmniRetarget; a contradicting value is an error)."""
    unit_scale: float | None = Field(default=None, gt=0.0, le=1000.0)
    """Metres per file unit; None = the format's default (bvh 0.01: centimetres, as LAFAN1;
    others 1.0). bvh, xsens, mocap53, humanml3d, intermimic (amass: the body model's units)."""
    up_axis: UpAxis | None = None
    """Up axis of the file where the format leaves it open: bvh (default y), xsens (default z),
    mocap53 (default z). Formats with a fixed frame refuse a contradicting value."""
    subject_height: float | None = Field(default=None, gt=0.5, lt=2.5)
    """Standing height of the subject, m, when known (overrides the format's source)."""
    floor: FloorRule = "lowest_foot"
    """``lowest_foot``: translate the clip (and its object) so that the lowest foot joint over the
    whole clip is at z = 0. ``file``: keep the file's heights."""
    xsens: XsensFitConfig = Field(default_factory=XsensFitConfig)
    """The Xsens → SMPL fit. xsens."""

    @classmethod
    def parse(cls, data: Mapping[str, Any] | None) -> FormatOptions:
        """Validate untrusted options (an API body, a CLI mapping).

        Raises:
            InvalidInput: ``field`` is the dotted path of the first bad option.
        """
        try:
            return cls.model_validate(dict(data or {}))
        except ValidationError as exc:
            err = exc.errors()[0]
            field = ".".join(str(p) for p in err["loc"]) or "options"
            raise InvalidInput(field, err["msg"]) from None
