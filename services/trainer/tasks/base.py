"""A trainer task is a typed config: scene objects, reward weights, randomisation, task terms.

Names match the prior's task templates (``protos.tasks.TASK_NAMES``). A task subclass gives
its nominal scene (:meth:`TaskConfig.objects`), how an episode places it and where the
interaction point and time t_g are (:meth:`TaskConfig.episode`: from the clip's
``meta["task"]`` when the prior generated it, else derived from the reference), the task reward
and the success test (paper appendix, "Task-specific Rewards").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from protos.errors import InvalidInput
from protos.policy import AUTONOMOUS_OBSERVATION, ObsTerm
from protos.tasks import SceneObject, TaskInstance
from services.trainer.mdp import critic as cr
from services.trainer.mdp import rewards as rw
from services.trainer.mdp import terminations as tm
from services.trainer.mdp.terms import CriticTerm, RewardTerm, TerminationTerm
from services.trainer.mdp.view import StepView
from services.trainer.scene import FEET, KEY_BODIES

__all__ = [
    "FEET_AND_WRISTS",
    "DomainRandomization",
    "EpisodeTask",
    "TaskConfig",
    "default_critic",
    "default_rewards",
    "default_terminations",
    "feet_only_terminations",
    "goal_frame_of",
]


def default_rewards() -> tuple[RewardTerm, ...]:
    """The shared reward terms (weights per second; the env multiplies their sum by the step dt).

    Tracking kernels and regularisers as mjlab's G1 tracking task (``body_pos`` 1, root terms 0.5,
    ``action_rate`` −0.1, ``joint_limits`` −10), the part of the targets the gateway's clamps cut
    (``target_clamp`` −1 per rad; ours, after run E); the alive bonus and the termination penalty of the
    DreamControl code (−200 per termination, i.e. −4 at 50 Hz: worth 1 s of perfect tracking plus
    the alive bonus over several seconds, so falling is never the cheaper way out).
    """
    return (
        RewardTerm("root_pos", rw.root_pos, 0.5),
        RewardTerm("root_ori", rw.root_ori, 0.5),
        RewardTerm("body_pos", rw.body_pos, 1.0),
        RewardTerm("joint_pos", rw.joint_pos, 1.0),
        RewardTerm("root_lin_vel", rw.root_lin_vel, 0.5),
        RewardTerm("root_ang_vel", rw.root_ang_vel, 0.5),
        RewardTerm("alive", rw.alive, 1.0),
        RewardTerm("terminated", rw.terminated, -200.0),
        RewardTerm("action_rate", rw.action_rate, -0.1),
        RewardTerm("joint_limits", rw.joint_limits, -10.0),
        RewardTerm("target_clamp", rw.target_clamp, -1.0),
        RewardTerm("torques", rw.torques, -0.01),
        RewardTerm("foot_slip", rw.foot_slip, -0.5),
    )


FEET_AND_WRISTS: tuple[str, ...] = (
    "left_ankle_roll_link",
    "right_ankle_roll_link",
    "left_wrist_yaw_link",
    "right_wrist_yaw_link",
)
"""Key bodies whose height deviation ends an episode by default (BeyondMimic: ankles and wrists)."""


def default_terminations(
    end_effectors: tuple[str, ...] = FEET_AND_WRISTS, end_effector_m: float = 0.25
) -> tuple[TerminationTerm, ...]:
    """BeyondMimic's terminations plus a fall test (``mdp.terminations``).

    Args:
        end_effectors: Key bodies (``scene.KEY_BODIES``) whose height deviation ends an episode.
        end_effector_m: That deviation, m.

    Raises:
        InvalidInput: ``terminations.end_effector_height.bodies`` names a body that is not a key body.
    """
    unknown = [b for b in end_effectors if b not in KEY_BODIES]
    if unknown:
        raise InvalidInput(
            "terminations.end_effector_height.bodies", f"not key bodies: {unknown} (known: {KEY_BODIES})"
        )
    bodies = tuple(KEY_BODIES.index(b) for b in end_effectors)
    return (
        TerminationTerm("root_height", tm.root_height, {"threshold": 0.25}),
        TerminationTerm("root_tilt", tm.root_tilt, {"threshold": 0.8}),
        TerminationTerm(
            "end_effector_height", tm.end_effector_height, {"threshold": end_effector_m, "bodies": bodies}
        ),
        TerminationTerm("bad_floor_contact", tm.bad_floor_contact, {"clearance": 0.05}),
    )


def feet_only_terminations() -> tuple[TerminationTerm, ...]:
    """:func:`default_terminations` with the end-effector height test on the feet (ankles) only.

    Every skill task uses it: the hands are shaped by the task reward from the default arms, and a
    wrist test ends episodes before the arms are learnt (Punch: 60 of 64 episodes in the second
    before t_g; the first Deep Squat run: 80–99 % of its episodes, every one < 1 s).
    """
    return default_terminations(FEET)


def default_critic() -> tuple[CriticTerm, ...]:
    """Privileged critic inputs (``mdp.critic``) added to the noiseless policy observation."""
    return (
        CriticTerm("base_lin_vel_b", cr.base_lin_vel_b, 3),
        CriticTerm("root_pos_error", cr.root_pos_error, 3),
        CriticTerm("body_pos_error", cr.body_pos_error, 3 * len(KEY_BODIES)),
        CriticTerm("joint_pos_error", cr.joint_pos_error, 29),
        CriticTerm("goal_time", cr.goal_time, 1),
        CriticTerm("target_error", cr.target_error, 3),
    )


@dataclass(frozen=True, kw_only=True)
class DomainRandomization:
    """Per-episode randomisation ranges (mjlab/BeyondMimic-style magnitudes)."""

    friction: tuple[float, float] = (0.5, 1.25)
    """Scale of every geom's and contact pair's sliding friction (``g1_scene.scale_friction``)."""
    mass_scale: tuple[float, float] = (0.9, 1.1)
    """Scale of the pelvis and torso masses."""
    com_offset_m: float = 0.025
    """Uniform ± offset of the torso centre of mass, m."""
    push_interval_s: tuple[float, float] = (1.0, 3.0)
    """Time between pushes, s."""
    push_velocity: float = 0.5
    """Uniform ± root xy velocity change of a push, m/s."""
    obs_noise: dict[str, float] = field(
        default_factory=lambda: {
            "base_ang_vel": 0.2,
            "projected_gravity": 0.05,
            "joint_pos_rel": 0.01,
            "joint_vel_rel": 0.5,
        }
    )
    """Uniform ± noise per observation term, before its scale."""
    object_pos_m: float = 0.02
    """Uniform ± offset of object positions (and the interaction point), m."""
    init_joint_pos: float = 0.05
    """Uniform ± noise on the initial joint positions, rad."""
    init_root_pos_m: float = 0.02
    """Uniform ± noise on the initial root xy, m."""


@dataclass(frozen=True)
class EpisodeTask:
    """Where one episode's objects are and what it asks.

    Attributes:
        object_poses: Object name → (7,) start-frame pose (xyz, quat w x y z).
        target_pos: (3,) interaction point, m (start frame = world).
        goal_frame: t_g in frames of the control rate.
        object_sizes: Object name → (3,) full extents for this episode, m (others: nominal).
    """

    object_poses: dict[str, np.ndarray]
    target_pos: np.ndarray
    goal_frame: int
    object_sizes: dict[str, np.ndarray] = field(default_factory=dict)


def goal_frame_of(instance: TaskInstance, hz: float, event: str = "contact") -> int | None:
    """The instance's event frame converted from its fps to ``hz`` (None without the event)."""
    if event not in instance.events:
        return None
    return round(instance.events[event] / instance.fps * hz)


@dataclass(frozen=True, kw_only=True)
class TaskConfig:
    """Base of every trainer task (the ``none`` task: tracking only)."""

    name: str = "none"
    """Task name (``protos.tasks.TASK_NAMES`` or ``none``)."""
    observations: tuple[ObsTerm, ...] = AUTONOMOUS_OBSERVATION
    """The policy's observation layout (``protos.observations`` terms, exported in the policy
    metadata): proprioception, the task object's pose in the pelvis frame, the episode clock."""
    rewards: tuple[RewardTerm, ...] = field(default_factory=default_rewards)
    """Shared reward terms; :meth:`reward_terms` adds the task's own."""
    terminations: tuple[TerminationTerm, ...] = field(default_factory=default_terminations)
    """Early terminations (failures)."""
    critic: tuple[CriticTerm, ...] = field(default_factory=default_critic)
    """Privileged critic inputs."""
    domain: DomainRandomization = field(default_factory=DomainRandomization)
    """Domain randomisation."""
    task_weight: float = 2.0
    """Weight of :meth:`task_reward` (per second, like every reward)."""
    window_s: float = 0.5
    """Half-width of the interval around t_g where the task reward and success count, s."""
    hold_s: float = 1.0
    """After the clip's last frame the episode goes on this long with the reference held at that
    frame (the policy learns to stay up after the skill; the clock phase rests at 1), s."""

    def objects(self) -> tuple[SceneObject, ...]:
        """The nominal scene (object set and sizes; poses are set per episode)."""
        return ()

    def episode(
        self,
        instance: TaskInstance | None,
        hand_pos: np.ndarray,
        key_pos: np.ndarray,
        rng: np.random.Generator | None,
    ) -> EpisodeTask:
        """Place the scene for one episode of a clip.

        Args:
            instance: The clip's task instance (prior batches), or None.
            hand_pos: (T, 2, 3) the clip's reference hand sites.
            key_pos: (T, K, 3) the clip's reference key bodies.
            rng: Random generator for the object-pose randomisation; None = none.
        """
        return EpisodeTask({}, np.zeros(3), 0)

    def in_window(self, v: StepView) -> torch.Tensor:
        """(N,) bool: the reference frame is within ``window_s`` of t_g."""
        hz = 50.0
        return torch.abs(v.frame - v.goal_frame) <= round(self.window_s * hz)

    def task_reward(self, v: StepView) -> torch.Tensor:
        """(N,) the task reward (0 for the tracking-only task)."""
        return torch.zeros(v.frame.shape[0], dtype=v.root_pos.dtype)

    def reward_terms(self) -> tuple[RewardTerm, ...]:
        """Every reward term the env sums: the shared ones and the task reward."""
        if self.task_weight == 0.0:
            return self.rewards
        return (*self.rewards, RewardTerm("task", self.task_reward, self.task_weight))

    def success(self, v: StepView) -> torch.Tensor:
        """(N,) bool: the task is achieved at this step by the paper's criterion (latched per episode)."""
        return torch.zeros(v.frame.shape[0], dtype=torch.bool)

    def success_strict(self, v: StepView) -> torch.Tensor:
        """(N,) bool: a stricter criterion reported beside the paper's (default: the same)."""
        return self.success(v)

    @property
    def command_object(self) -> str | None:
        """The scene object a task command's target places (None: the task takes no target)."""
        return None

    def control_error(self, v: StepView) -> torch.Tensor:
        """(N,) distance between the intended and the actual interaction point, m (min over the window)."""
        return torch.zeros(v.frame.shape[0], dtype=v.root_pos.dtype)
