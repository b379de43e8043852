"""Reference motions for tracking: loading, per-frame targets (FK), failure-adaptive start phases.

A :class:`ReferenceBank` holds every clip of a batch at the control rate, concatenated frame-wise
so that the env indexes all N environments' targets with one fancy-index per step. Key-body and
hand positions come from forward kinematics of the reference on the G1 model, once, at load.

:class:`AdaptivePhaseSampler` draws episode starts (clip, frame) from 1-s bins weighted by their
recent failure rate plus a uniform floor (BeyondMimic's adaptive sampling): the bins where the
policy falls are replayed more often.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from protos.embodiment import JOINT_NAMES, g1, load_model
from protos.errors import InvalidInput
from protos.reference_motion import ReferenceMotion
from protos.tasks import TaskInstance
from protos.trajectory import RobotTrajectory
from protos.trajectory_formats import from_mjlab_npz
from services.trainer.scene import HANDS, KEY_BODIES

__all__ = [
    "DEFAULT_CUTOFF_HZ",
    "DEFAULT_ROOT_CUTOFF_HZ",
    "AdaptivePhaseSampler",
    "ReferenceBank",
    "gaussian_lowpass",
    "load_trajectories",
    "smooth_trajectory",
]

DEFAULT_CUTOFF_HZ = 8.0
"""Low-pass cutoff applied to references before tracking, Hz. The prior samples at 20 fps, and
resampling to the 50 Hz control rate interpolates linearly, which leaves a velocity kink every
2.5 frames that the PD loop turns into torque spikes; 8 Hz removes them (and sensor-rate jitter
of retargeted mocap) while keeping a punch's reach (the demo Punch batch: the wrist's closest
approach to its target moves by ≤ 6 mm, against 2–4 cm at 6 Hz). Clips at ≤ 16 fps pass unfiltered
(the cutoff is at or above their Nyquist rate)."""

DEFAULT_ROOT_CUTOFF_HZ: float | None = None
"""Low-pass cutoff of the root (pelvis) position and orientation, Hz; None = the joints' cutoff.
A lower one (e.g. 3 Hz, ``--root-cutoff-hz``) calms the prior's pelvis wobble: on the demo Punch
batch the median pelvis speed is 0.34 m/s at 8 Hz and 0.13 m/s at 3 Hz, and a first-frame glitch
of ~1 m/s (which every episode starting there inherits as its initial velocity) drops to 0.3 m/s.
Not the default: the documented Punch runs used the joints' 8 Hz, and 3 Hz has not been measured
in training (a 6-iteration pilot showed no difference)."""

logger = logging.getLogger(__name__)


def load_trajectories(path: Path) -> list[RobotTrajectory]:
    """Every RobotTrajectory ``.npz`` in a directory (sorted by name), or one file.

    Raises:
        InvalidInput: ``references`` missing, empty, or a file that is not a RobotTrajectory.
    """
    if path.is_file():
        files = [path]
    elif path.is_dir():
        files = sorted(path.glob("*.npz"))
    else:
        raise InvalidInput("references", f"{path} does not exist")
    if not files:
        raise InvalidInput("references", f"{path} holds no .npz RobotTrajectory files")
    return [_load_any(f) for f in files]


def _load_any(path: Path) -> RobotTrajectory:
    """A RobotTrajectory file, or an mjlab / holosoma whole-body-tracking ``.npz`` (G1-native clips)."""
    try:
        return RobotTrajectory.load(path)
    except InvalidInput as exc:
        try:
            return from_mjlab_npz(path)
        except InvalidInput:
            raise exc from None


def _task_of(traj: RobotTrajectory) -> TaskInstance | None:
    raw = traj.meta.get("task") if isinstance(traj.meta, dict) else None
    if raw is None:
        return None
    try:
        return TaskInstance.model_validate(raw)
    except ValueError:
        logger.warning("ignoring malformed meta.task of %s", traj.source or "a reference")
        return None


def gaussian_lowpass(x: np.ndarray, cutoff_hz: float, fps: float) -> np.ndarray:
    """Zero-phase Gaussian low-pass of ``x`` (T, ...) along time (reflected ends).

    The kernel's half-power frequency is ``cutoff_hz``: σ_t = √(ln 2) / (2π f_c) s.
    """
    sigma = np.sqrt(np.log(2.0)) / (2.0 * np.pi * cutoff_hz) * fps
    radius = int(np.ceil(3.0 * sigma))
    if radius < 1 or x.shape[0] < 2:
        return np.array(x, dtype=np.float64)
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    k /= k.sum()
    pad = min(radius, x.shape[0] - 1)
    padded = np.pad(np.asarray(x, dtype=np.float64), [(pad, pad)] + [(0, 0)] * (x.ndim - 1), mode="reflect")
    if pad < radius:  # clip shorter than the kernel: edge-extend the rest
        extra = radius - pad
        padded = np.pad(padded, [(extra, extra)] + [(0, 0)] * (x.ndim - 1), mode="edge")
    flat = padded.reshape(padded.shape[0], -1)
    out = np.stack([np.convolve(flat[:, j], k, mode="valid") for j in range(flat.shape[1])], axis=1)
    return out.reshape(x.shape)


def smooth_trajectory(
    traj: RobotTrajectory, cutoff_hz: float, root_cutoff_hz: float | None = None
) -> RobotTrajectory:
    """``traj`` with its joints low-passed at ``cutoff_hz`` and its root at ``root_cutoff_hz``.

    ``root_cutoff_hz`` None: the root at ``cutoff_hz`` too.

    Quaternions are sign-aligned frame to frame, filtered component-wise and renormalised (for
    the small rotations within one kernel width this equals filtering on the tangent space).
    Joint positions stay inside the G1's limits. Hand commands and objects are unchanged.
    """
    root_hz = cutoff_hz if root_cutoff_hz is None else root_cutoff_hz

    def passes(hz: float) -> bool:
        return hz <= 0.0 or hz >= traj.fps / 2.0

    if passes(cutoff_hz) and passes(root_hz):
        return traj
    quat = np.array(traj.root_quat, dtype=np.float64)
    root_pos = np.array(traj.root_pos, dtype=np.float64)
    if not passes(root_hz):
        flips = np.cumprod(np.where(np.sum(quat[1:] * quat[:-1], axis=1) < 0.0, -1.0, 1.0))
        quat[1:] *= flips[:, None]
        quat = gaussian_lowpass(quat, root_hz, traj.fps)
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        root_pos = gaussian_lowpass(root_pos, root_hz, traj.fps)
    joints = np.array(traj.joint_pos, dtype=np.float64)
    if not passes(cutoff_hz):
        robot = g1()
        joints = np.clip(gaussian_lowpass(joints, cutoff_hz, traj.fps), robot.pos_lower, robot.pos_upper)
    return dataclasses.replace(traj, root_pos=root_pos, root_quat=quat, joint_pos=joints)


@dataclass(frozen=True)
class ReferenceBank:
    """All clips of a batch at the control rate, concatenated (F frames in total, C clips).

    Attributes:
        hz: Frame rate (control rate), Hz.
        motions: The clips.
        tasks: Per clip, the task instance it was generated for (prior batches), else None.
        clip_start: (C,) first frame of each clip in the concatenation.
        clip_len: (C,) frames per clip.
        joint_pos: (F, 29) rad.
        joint_vel: (F, 29) rad/s.
        root_pos: (F, 3) m.
        root_quat: (F, 4) w x y z.
        root_lin_vel_w: (F, 3) world-frame root velocity, m/s.
        root_ang_vel_b: (F, 3) root-frame angular velocity, rad/s.
        root_features: (F, 10) the ``ref_root`` observation quantities (``ReferenceMotion.root``).
        hand_state: (F, 2) hand commands.
        key_pos: (F, len(KEY_BODIES), 3) key-body positions, m.
        hand_pos: (F, 2, 3) hand site positions, m.
        object_pose: (F, 7) object pose (NaN where the clip has none).
    """

    hz: float
    motions: tuple[ReferenceMotion, ...]
    tasks: tuple[TaskInstance | None, ...]
    clip_start: np.ndarray
    clip_len: np.ndarray
    joint_pos: np.ndarray
    joint_vel: np.ndarray
    root_pos: np.ndarray
    root_quat: np.ndarray
    root_lin_vel_w: np.ndarray
    root_ang_vel_b: np.ndarray
    root_features: np.ndarray
    hand_state: np.ndarray
    key_pos: np.ndarray
    hand_pos: np.ndarray
    object_pose: np.ndarray

    @property
    def num_clips(self) -> int:
        """Number of clips C."""
        return len(self.motions)

    @classmethod
    def from_trajectories(
        cls,
        trajectories: Sequence[RobotTrajectory],
        hz: float,
        cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
        root_cutoff_hz: float | None = DEFAULT_ROOT_CUTOFF_HZ,
    ) -> ReferenceBank:
        """Low-pass every clip, resample it to ``hz`` and run FK.

        :func:`smooth_trajectory`: joints at ``cutoff_hz``, the root at ``root_cutoff_hz``;
        ``cutoff_hz`` None = raw.

        Raises:
            InvalidInput: No clip, or a clip shorter than 1 s.
        """
        if not trajectories:
            raise InvalidInput("references", "no reference trajectories")
        if cutoff_hz is not None:
            trajectories = [smooth_trajectory(t, cutoff_hz, root_cutoff_hz) for t in trajectories]
        motions = [ReferenceMotion.from_trajectory(t, hz) for t in trajectories]
        for i, m in enumerate(motions):
            if m.num_frames < int(hz):
                raise InvalidInput(f"references.{i}", f"clip has {m.num_frames} frames at {hz} Hz (< 1 s)")
        model = load_model("mjx", scene=True)
        data = mujoco.MjData(model)
        jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
        qadr = model.jnt_qposadr[jids]
        bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) for b in KEY_BODIES]
        sites = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, s) for s in HANDS]
        key_pos, hand_pos = [], []
        for m in motions:
            kp = np.empty((m.num_frames, len(bodies), 3))
            hp = np.empty((m.num_frames, 2, 3))
            for f in range(m.num_frames):
                data.qpos[:3], data.qpos[3:7], data.qpos[qadr] = m.root_pos[f], m.root_quat[f], m.joint_pos[f]
                mujoco.mj_kinematics(model, data)
                kp[f], hp[f] = data.xpos[bodies], data.site_xpos[sites]
            key_pos.append(kp)
            hand_pos.append(hp)
        lens = np.array([m.num_frames for m in motions])

        def cat(arrays: Sequence[np.ndarray]) -> np.ndarray:
            return np.ascontiguousarray(np.concatenate(arrays, axis=0))

        obj = [
            m.object_pose if m.object_pose is not None else np.full((m.num_frames, 7), np.nan)
            for m in motions
        ]
        return cls(
            hz=float(hz),
            motions=tuple(motions),
            tasks=tuple(_task_of(t) for t in trajectories),
            clip_start=np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64),
            clip_len=lens.astype(np.int64),
            joint_pos=cat([m.joint_pos for m in motions]),
            joint_vel=cat([np.gradient(m.joint_pos, 1.0 / hz, axis=0) for m in motions]),
            root_pos=cat([m.root_pos for m in motions]),
            root_quat=cat([m.root_quat for m in motions]),
            root_lin_vel_w=cat([np.gradient(m.root_pos, 1.0 / hz, axis=0) for m in motions]),
            root_ang_vel_b=cat([m.root[:, 7:10] for m in motions]),
            root_features=cat([m.root for m in motions]),
            hand_state=cat([m.hand_state for m in motions]),
            key_pos=cat(key_pos),
            hand_pos=cat(hand_pos),
            object_pose=cat(obj),
        )


class AdaptivePhaseSampler:
    """Episode starts from failure-weighted bins of ``bin_s`` seconds (BeyondMimic).

    ``p(bin) = (1 − uniform) · fail_ema / Σ fail_ema + uniform / n_bins``; a bin's failure EMA
    moves towards 1 when an episode that started in it terminates early, towards 0 otherwise.
    """

    def __init__(
        self, bank: ReferenceBank, bin_s: float = 1.0, uniform: float = 0.3, ema: float = 0.1, seed: int = 0
    ) -> None:
        """Split every clip of ``bank`` into bins (not the last half bin: it ends an episode at once)."""
        self.bank = bank
        frames = max(1, round(bin_s * bank.hz))
        clips, starts, stops = [], [], []
        for c, n in enumerate(bank.clip_len):
            usable = max(1, int(n) - frames // 2)
            for b in range(0, usable, frames):
                clips.append(c)
                starts.append(b)
                stops.append(min(b + frames, usable))
        self.bin_clip = np.array(clips)
        self.bin_start = np.array(starts)
        self.bin_stop = np.array(stops)
        self.fail = np.zeros(len(clips))
        self.uniform, self.ema = uniform, ema
        self.rng = np.random.default_rng(seed)

    @property
    def probabilities(self) -> np.ndarray:
        """(n_bins,) current sampling probabilities."""
        n = len(self.fail)
        total = self.fail.sum()
        adaptive = self.fail / total if total > 0 else np.full(n, 1.0 / n)
        return (1.0 - self.uniform) * adaptive + self.uniform / n

    def sample(self, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw ``count`` starts: (bin, clip, frame-in-clip) index arrays."""
        bins = self.rng.choice(len(self.fail), size=count, p=self.probabilities)
        frame = self.rng.integers(self.bin_start[bins], self.bin_stop[bins])
        return bins, self.bin_clip[bins], frame

    def bin_of(self, clips: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """The bin index holding each (clip, frame) start (the last bin of its clip past the end)."""
        out = np.empty(len(clips), dtype=np.int64)
        for j, (c, f) in enumerate(zip(clips, frames, strict=True)):
            mine = np.flatnonzero(self.bin_clip == c)
            k = np.searchsorted(self.bin_start[mine], f, side="right") - 1
            out[j] = mine[max(0, k)]
        return out

    def update(self, bins: np.ndarray, failed: np.ndarray) -> None:
        """Record the outcome of episodes that started in ``bins`` (failed: terminated early)."""
        for b, f in zip(bins, failed, strict=True):  # a handful of episodes per step
            self.fail[b] += self.ema * (float(f) - self.fail[b])
