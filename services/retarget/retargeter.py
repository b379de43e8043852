"""Human clips → G1 RobotTrajectory files on the shared optimiser (paper §III-A, Eq. 1).

Per call: resample every clip to ``config.fps``, cut long clips into overlapping windows, pad
windows to a bucket length and batches to ``config.batch_size`` (fixed shapes ⇒ one compilation per
bucket), warm-start from a cheap per-frame pass (root from the scaled pelvis, heading from hips and
shoulders, joints at the nominal pose), solve, cross-fade overlapping windows, measure.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from protos import embodiment as emb
from protos.human import REQUIRED_HUMAN_JOINTS, HumanClip
from protos.metrics import foot_skating_ratio, joint_limit_violations, joint_velocity_violations
from protos.rotations import mat_to_quat_np
from protos.trajectory import RobotTrajectory
from services.common.kinematics import retarget as shared
from services.common.kinematics.keypoints import frame_poses
from services.retarget.config import RetargetConfig

__all__ = ["RetargetMetrics", "RetargetResult", "Retargeter", "source_contacts"]

log = logging.getLogger(__name__)

_ROBOT_FRAMES = shared.RETARGET_FRAMES
_SOLE = np.array([emb.FOOT_SOLE_POINTS["heel"], emb.FOOT_SOLE_POINTS["toe"]])


@dataclass(frozen=True)
class RetargetMetrics:
    """Quality of one retargeted clip.

    Attributes:
        kp_err_mean_m: Mean distance of the 13 robot keypoints to the scaled source joints, m.
        kp_err_max_m: Largest such distance, m.
        skate_ratio: Foot-skating ratio of the robot (``protos.metrics.foot_skating_ratio``).
        source_skate_ratio: The same metric on the scaled source feet (for comparison).
        limit_violations: Joint position entries outside the MJCF limits (always 0: projected).
        velocity_violations: Joint speed entries above the URDF limits.
        penetration_m: Deepest sole point below the floor, m (≥ 0).
        scale: Human → robot length scale used.
    """

    kp_err_mean_m: float
    kp_err_max_m: float
    skate_ratio: float
    source_skate_ratio: float
    limit_violations: int
    velocity_violations: int
    penetration_m: float
    scale: float

    def as_dict(self) -> dict[str, float | int]:
        """JSON-ready view."""
        return dict(self.__dict__)


@dataclass(frozen=True)
class RetargetResult:
    """One retargeted clip: the trajectory and its metrics."""

    name: str
    trajectory: RobotTrajectory
    metrics: RetargetMetrics


def source_contacts(clip: HumanClip, config: RetargetConfig) -> np.ndarray:
    """(T, 2) left/right contacts of a human clip: toe (else ankle) low and slow.

    Heights are taken relative to the point's lowest height in the clip, so an ankle joint that
    never goes below ~8 cm still reads as "on the floor" when the foot is flat.
    """
    names = [f"{s}_toe" if f"{s}_toe" in clip.joint_names else f"{s}_ankle" for s in ("left", "right")]
    return shared.foot_contacts(
        clip.joints(names), clip.fps, config.contact_height_m, config.contact_speed_mps
    )


@dataclass
class _Window:
    clip: int
    start: int
    length: int
    bucket: int


class Retargeter:
    """Retargets batches of human clips; reuse one instance so compiled solvers are reused."""

    def __init__(self, config: RetargetConfig | None = None) -> None:
        self.config = config or RetargetConfig()
        g = emb.g1()
        self._g = g
        self._q_nominal = g.lock_waist(g.default_pos) if self.config.solver.lock_waist else g.default_pos

    # ------------------------------------------------------------------ planning

    def _windows(self, lengths: Sequence[int]) -> list[_Window]:
        cfg = self.config
        longest = max(cfg.buckets)
        out: list[_Window] = []
        for c, T in enumerate(lengths):
            if longest >= T:
                bucket = min(b for b in cfg.buckets if b >= T)
                out.append(_Window(c, 0, T, bucket))
                continue
            stride = longest - cfg.window_overlap
            starts = list(range(0, T - longest + 1, stride))
            if starts[-1] != T - longest:
                starts.append(T - longest)
            out.extend(_Window(c, s, longest, longest) for s in starts)
        return out

    @staticmethod
    def _scale(clip: HumanClip, default_height: float) -> float:
        return emb.ROBOT_HEIGHT_M / (clip.subject_height or default_height)

    # ------------------------------------------------------------------ solving

    def _solve_batch(
        self, windows: list[_Window], human: list[np.ndarray], contacts: list[np.ndarray], scales: list[float]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        cfg = self.config
        B, L = cfg.batch_size, windows[0].bucket
        K = len(REQUIRED_HUMAN_JOINTS)
        target = np.zeros((B, L, K, 3), np.float32)
        mask = np.zeros((B, L), np.float32)
        contact = np.zeros((B, L, 2), np.float32)
        slots: list[int] = []
        scale_index = np.zeros(B, np.int32)
        log_s0 = np.zeros(B, np.float32)
        for b in range(B):
            w = windows[b] if b < len(windows) else windows[0]  # padding rows copy a real window
            seg = human[w.clip][w.start : w.start + w.length]
            target[b, : w.length] = seg
            target[b, w.length :] = seg[-1]
            contact[b, : w.length] = contacts[w.clip][w.start : w.start + w.length]
            if b < len(windows):
                mask[b, : w.length] = 1.0
                if w.clip not in slots:
                    slots.append(w.clip)
                scale_index[b] = slots.index(w.clip)
                log_s0[scale_index[b]] = math.log(scales[w.clip])
        out = shared.solve_retarget(
            target, mask, contact, log_s0, scale_index, self._q_nominal, cfg.fps, cfg.weights, cfg.solver
        )
        return out.q, out.root_pos, out.root_rot, out.scale

    def retarget(self, clips: Sequence[HumanClip]) -> list[RetargetResult]:
        """Retarget clips (any lengths ≥ 2 frames) to G1 trajectories at ``config.fps``."""
        cfg = self.config
        clips = [c.resample(cfg.fps) if c.fps != cfg.fps else c for c in clips]
        human = [c.joints(REQUIRED_HUMAN_JOINTS).astype(np.float32) for c in clips]
        contacts = [source_contacts(c, cfg) for c in clips]
        scales = [self._scale(c, cfg.default_human_height_m) for c in clips]
        T = [c.num_frames for c in clips]
        acc_q = [np.zeros((t, emb.NUM_JOINTS)) for t in T]
        acc_p = [np.zeros((t, 3)) for t in T]
        acc_r = [np.zeros((t, 4)) for t in T]
        acc_w = [np.zeros((t, 1)) for t in T]
        acc_s = [[0.0, 0.0] for _ in T]
        windows = self._windows(T)
        for bucket in sorted({w.bucket for w in windows}):
            group = [w for w in windows if w.bucket == bucket]
            for i in range(0, len(group), cfg.batch_size):
                batch = group[i : i + cfg.batch_size]
                q, p, rot, s = self._solve_batch(batch, human, contacts, scales)
                for b, w in enumerate(batch):
                    wt = self._fade(w, T[w.clip])[:, None]
                    sl = slice(w.start, w.start + w.length)
                    quat = mat_to_quat_np(rot[b, : w.length])
                    ref = acc_r[w.clip][sl]
                    flip = np.sum(quat * ref, axis=-1, keepdims=True) < 0
                    quat = np.where(flip, -quat, quat)
                    acc_q[w.clip][sl] += wt * q[b, : w.length]
                    acc_p[w.clip][sl] += wt * p[b, : w.length]
                    acc_r[w.clip][sl] += wt * quat
                    acc_w[w.clip][sl] += wt
                    acc_s[w.clip][0] += float(s[b]) * w.length
                    acc_s[w.clip][1] += w.length
        results = []
        for c, clip in enumerate(clips):
            wsum = np.maximum(acc_w[c], 1e-9)
            q = acc_q[c] / wsum
            root_quat = acc_r[c] / np.linalg.norm(acc_r[c], axis=-1, keepdims=True)
            scale = acc_s[c][0] / acc_s[c][1]
            obj = None
            if clip.object_pose is not None:
                obj = clip.object_pose.copy()
                obj[:, :3] *= scale
            traj = RobotTrajectory(
                fps=cfg.fps,
                root_pos=acc_p[c] / wsum,
                root_quat=root_quat,
                joint_pos=np.clip(q, self._g.pos_lower, self._g.pos_upper),
                object_pose=obj,
                text=clip.texts[0].text if clip.texts else "",
                source=clip.source,
                meta={
                    "name": clip.name,
                    "retarget_scale": scale,
                    "texts": [t.__dict__ for t in clip.texts],
                    "source_fps": clip.fps,
                    **({"subject_height": clip.subject_height} if clip.subject_height else {}),
                },
            )
            metrics = self.measure(traj, human[c] * scale)
            results.append(RetargetResult(clip.name, traj, metrics))
        return results

    def _fade(self, w: _Window, total: int) -> np.ndarray:
        """Cross-fade weights of a window: ramps over the overlaps with its neighbours."""
        ov = self.config.window_overlap
        wt = np.ones(w.length)
        if w.start > 0:
            wt[:ov] = np.linspace(0.0, 1.0, ov + 2)[1:-1]
        if w.start + w.length < total:
            wt[-ov:] = np.minimum(wt[-ov:], np.linspace(1.0, 0.0, ov + 2)[1:-1])
        return wt

    def measure(self, traj: RobotTrajectory, scaled_source: np.ndarray) -> RetargetMetrics:
        """Metrics of a trajectory against its (T, 13, 3) scaled source joints."""
        frames = (*_ROBOT_FRAMES, "left_ankle_roll_link", "right_ankle_roll_link")
        pos, rot = frame_poses(frames, traj.root_pos, traj.root_quat, traj.joint_pos)
        err = np.linalg.norm(pos[:, : len(_ROBOT_FRAMES)] - scaled_source, axis=-1)
        sole = pos[:, -2:, None, :] + np.einsum("tfij,pj->tfpi", rot[:, -2:], _SOLE)  # (T, 2, 2, 3)
        lowest = np.take_along_axis(sole, np.argmin(sole[..., 2], axis=-1)[..., None, None], axis=2)[:, :, 0]
        src_feet = scaled_source[:, [5, 6]].copy()
        src_feet[..., 2] -= src_feet[..., 2].min(axis=0, keepdims=True)
        return RetargetMetrics(
            kp_err_mean_m=float(err.mean()),
            kp_err_max_m=float(err.max()),
            skate_ratio=foot_skating_ratio(lowest, traj.fps),
            source_skate_ratio=foot_skating_ratio(src_feet, traj.fps),
            limit_violations=joint_limit_violations(traj.joint_pos, self._g.pos_lower, self._g.pos_upper),
            velocity_violations=joint_velocity_violations(traj.joint_pos, traj.fps, self._g.vel_limit),
            penetration_m=float(max(0.0, -sole[..., 2].min())),
            scale=float(traj.meta["retarget_scale"]),
        )
