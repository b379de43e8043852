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

from protos.tasks import SceneObject, TaskInstance
from services.trainer.mdp.view import StepView

__all__ = ["DomainRandomization", "EpisodeTask", "TaskConfig", "TrackingWeights", "goal_frame_of"]


@dataclass(frozen=True, kw_only=True)
class TrackingWeights:
    """Weights of the shared tracking rewards and regularisers (``mdp.rewards``); 0 disables."""

    root_pos: float = 0.5
    root_ori: float = 0.5
    body_pos: float = 1.0
    joint_pos: float = 1.0
    root_lin_vel: float = 0.5
    root_ang_vel: float = 0.5
    action_rate: float = -0.05
    joint_limits: float = -10.0
    torques: float = -0.01
    foot_slip: float = -0.5
    root_planar_velocity: float = 0.0
    """Paper appendix: on for Deep Squat and Bimanual Pick."""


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
    tracking: TrackingWeights = field(default_factory=TrackingWeights)
    """Tracking reward weights."""
    domain: DomainRandomization = field(default_factory=DomainRandomization)
    """Domain randomisation."""
    task_weight: float = 2.0
    """Weight of :meth:`task_reward`."""
    only_positive_rewards: bool = True
    """Clip the per-step total at 0 (legged_gym's ``only_positive_rewards``): while the action-rate
    and limit costs of an untrained policy outweigh its tracking rewards, a negative step reward
    teaches it to end episodes early; clipped, falling only loses future reward."""
    window_s: float = 0.5
    """Half-width of the interval around t_g where the task reward and success count, s."""
    episode_s: float = 10.0
    """Longest episode, s (the clip's end also ends it, as a time-out)."""
    termination_height_m: float = 0.25
    """Root height deviation that ends an episode, m."""
    termination_tilt: float = 0.8
    """Gravity-direction deviation that ends an episode."""
    termination_end_effector_m: float = 0.25
    """End-effector height deviation that ends an episode, m."""
    termination_end_effectors: tuple[str, ...] = (
        "left_ankle_roll_link",
        "right_ankle_roll_link",
        "left_wrist_yaw_link",
        "right_wrist_yaw_link",
    )
    """Key bodies whose height deviation ends an episode (BeyondMimic: ankles and wrists)."""
    termination_contact_clearance_m: float | None = 0.05
    """Pelvis, torso, knees, shoulders or elbows this close to the floor end an episode, m
    (``terminations.bad_floor_contact``); None disables it."""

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

    def success(self, v: StepView) -> torch.Tensor:
        """(N,) bool: the task is achieved at this step (latched by the env over an episode)."""
        return torch.zeros(v.frame.shape[0], dtype=torch.bool)

    def control_error(self, v: StepView) -> torch.Tensor:
        """(N,) distance between the intended and the actual interaction point, m (min over the window)."""
        return torch.zeros(v.frame.shape[0], dtype=v.root_pos.dtype)
