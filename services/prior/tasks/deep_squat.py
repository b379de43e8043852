"""Deep Squat: the pelvis is conditioned low and slightly back (appendix).

The appendix samples p_pelvis at x ~ U(−0.15, −0.05), y ~ U(−0.04, 0.04), z ~ U(0.35, 0.45) but
gives no time; ``goal_frames`` is our choice. The feet are kept still by the post-optimisation
(foot slip and inter-foot distance costs, appendix: "Similar to Bimanual Pick").

A single-frame pelvis goal is not a squat on a prior that has seen few squats: the guidance pulls
that one frame down and the demo checkpoint answered with a 0.05–0.15 s dip of 0.3 m (3–5 g of
vertical acceleration, which no robot follows) between standing frames. So the goal holds the
pelvis at p for ``hold_s`` either side of t_g (the trainer's success window), and a ``path``
target eases it down from the standing pelvis over ``descent_s`` before the hold and back up
after it (a half-cosine: at most ~0.08 g for the deepest squat), holding it standing before and
after; the neck keypoint prompts the trunk to lean forward as it goes down (``lean_rad``). All
three are our additions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protos.embodiment import FEATURE_KEYPOINTS
from protos.tasks import FilterSpec, HandSchedule, KeypointTarget, Scene, TaskInstance
from services.prior.tasks.base import FeetStance, TaskTemplate, frame_in, spec, uniform
from services.prior.tasks.geometry import rest_frame_pose
from services.prior.tasks.post_optimize import PostOptWeights

__all__ = ["STANCE_WEIGHTS", "DeepSquatTask"]


def _xyz(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


STANCE_WEIGHTS = PostOptWeights(foot_slip=5.0, foot_distance=5.0)
"""Squat tasks weigh the appendix's foot-slip and inter-foot-distance penalties 5× the default."""


@dataclass(frozen=True, kw_only=True)
class DeepSquatTask(TaskTemplate):
    """Deep Squat config; positions in the start frame."""

    name = "deep_squat"
    feet: FeetStance | None = field(default_factory=FeetStance)
    """Feet held at the nominal stance (``base.FeetStance``; None: the appendix's prompts alone)."""
    text: str = "a person performs squats"
    num_frames: int = 120
    """6 s: down by the goal frame, then up again."""
    x_range_m: tuple[float, float] = (-0.15, -0.05)
    """Pelvis x ~ U(−0.15, −0.05) (appendix): the hips go back."""
    y_range_m: tuple[float, float] = (-0.04, 0.04)
    """Pelvis y ~ U(−0.04, 0.04) (appendix)."""
    z_range_m: tuple[float, float] = (0.35, 0.45)
    """Pelvis z ~ U(0.35, 0.45) (appendix; standing is 0.755 m)."""
    goal_frames: tuple[int, int] = (50, 70)
    """Frame of the lowest point (our choice: 2.5–3.5 s, the appendix gives none)."""
    hold_s: float = 0.5
    """The pelvis is held at p from t_g − hold to t_g + hold, s (0: the single goal frame)."""
    descent_s: float = 1.5
    """Length of the eased descent before the hold and of the rise after it, s; the pelvis is held
    standing outside them (0: no path, only the goal frames)."""
    lean_rad: float = 0.5
    """Forward pitch of the trunk at the bottom, rad, prompted through the neck keypoint (0: none).
    The G1's waist pitch is locked, so the pelvis itself must tip forward to keep the centre of mass
    over the feet with the hips back; unprompted, the demo prior leant the pelvis 17–23° backwards
    in the squat and put the centre of mass 1–12 cm behind the heels (``mj_forward``)."""
    filters: tuple[FilterSpec, ...] = (
        spec("target_error", keypoints=["pelvis"]),
        spec("root_height"),
        spec("foot_slip"),
        spec("foot_stability"),
    )
    post_weights: PostOptWeights = field(default_factory=lambda: STANCE_WEIGHTS)

    @property
    def _hold_frames(self) -> int:
        return round(self.hold_s * 20)

    @property
    def min_num_frames(self) -> int:
        """The latest goal frame and its hold, plus one frame to rise (a rise path is cut at the end)."""
        return max(self.goal_frames) + self._hold_frames + 2

    def depth(self, t_g: int, num_frames: int) -> np.ndarray:
        """(T,) how far down each frame is: 0 standing, 1 held at the goal, half-cosine ramps between."""
        n, h = round(self.descent_s * 20), self._hold_frames
        f = np.arange(num_frames)
        w = np.zeros(num_frames)
        w[np.abs(f - t_g) <= h] = 1.0
        if n > 0:
            for lo, sign in ((t_g - h - n, 1), (t_g + h + n, -1)):
                k = (f - lo) * sign  # 0 … n from the ramp's standing end to the hold
                ramp = (k > 0) & (k < n)
                w[ramp] = 0.5 - 0.5 * np.cos(np.pi * k[ramp] / n)
        return w

    def _sample(self, rng: np.random.Generator, num_frames: int) -> TaskInstance:
        p = (uniform(rng, self.x_range_m), uniform(rng, self.y_range_m), uniform(rng, self.z_range_m))
        t_g = frame_in(rng, self.goal_frames)
        h = self._hold_frames
        hold = tuple(range(t_g - h, t_g + h + 1))
        targets = [KeypointTarget(keypoint="pelvis", frames=hold, xyz=(p,), role="goal")]
        if self.descent_s > 0:
            kp = dict(FEATURE_KEYPOINTS)
            stand = rest_frame_pose(kp["pelvis"])[0]
            neck = rest_frame_pose(kp["neck"])[0] - stand
            w = self.depth(t_g, num_frames)
            pelvis = stand + w[:, None] * (np.asarray(p) - stand)
            free = tuple(int(f) for f in np.flatnonzero(w < 1.0))
            targets.append(
                KeypointTarget(
                    keypoint="pelvis", frames=free, xyz=tuple(_xyz(pelvis[f]) for f in free), role="path"
                )
            )
            if self.lean_rad:
                c, si = np.cos(w * self.lean_rad), np.sin(w * self.lean_rad)
                lean = np.stack(
                    [c * neck[0] + si * neck[2], np.full_like(w, neck[1]), c * neck[2] - si * neck[0]], 1
                )
                frames = tuple(range(num_frames))
                targets.append(
                    KeypointTarget(
                        keypoint="neck",
                        frames=frames,
                        xyz=tuple(_xyz(pelvis[f] + lean[f]) for f in frames),
                        role="path",
                    )
                )
        return TaskInstance(
            task=self.name,  # type: ignore[arg-type]
            text=self.text,
            num_frames=num_frames,
            targets=tuple(targets),
            hands=HandSchedule(),
            scene=Scene(),
            events={"contact": t_g},
            params={"x": p[0], "y": p[1], "z": p[2]},
        )
