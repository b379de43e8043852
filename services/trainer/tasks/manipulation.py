"""The appendix's object tasks: Pick, Pour, Bimanual Pick, Drawer Open, Vertical Wipe, Deep Squat.

Scene objects and names follow the prior's templates (``services/prior/tasks/``).

Each episode places the objects where the clip's task instance (``meta["task"]``, written by the
prior) put them; for a clip without one (a retargeted dataset), the objects are placed on the
reference itself — at the hand (or pelvis) position of the reference at t_g — so that the
reference solves the task and the policy is rewarded for doing what it shows.

Task rewards r1 (appendix, Table "Task-specific Rewards"): object height above ``h_thresh`` after
t_g (Pick 0.95 m; Pour and Deep Squat & Pick 0.65 m); drawer travel ≥ 0.05 m after t_g; wrist
within λ = 0.05 m of the target (Vertical Wipe); pelvis at its target height (Deep Squat).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from protos.tasks import SceneObject, SlideJoint, TaskInstance
from services.trainer.mdp import rewards as rw
from services.trainer.mdp.terms import RewardTerm, TerminationTerm
from services.trainer.mdp.view import StepView
from services.trainer.scene import KEY_BODIES
from services.trainer.tasks.base import (
    EpisodeTask,
    TaskConfig,
    default_rewards,
    feet_only_terminations,
    goal_frame_of,
)

__all__ = [
    "BimanualPickTask",
    "DeepSquatTask",
    "DrawerOpenTask",
    "ObjectTask",
    "PickTask",
    "PourTask",
    "VerticalWipeTask",
]

_RIGHT_WRIST = KEY_BODIES.index("right_wrist_yaw_link")
_LEFT_WRIST = KEY_BODIES.index("left_wrist_yaw_link")


def _with_planar_velocity() -> tuple[RewardTerm, ...]:
    """The shared rewards plus the planar root-velocity cost (appendix: Deep Squat, Bimanual Pick)."""
    return (*default_rewards(), RewardTerm("root_planar_velocity", rw.root_planar_velocity, -0.5))


def _with_hand_tracking() -> tuple[RewardTerm, ...]:
    """The shared rewards plus hand-closure tracking (tasks that grasp: Pick, Pour)."""
    return (*default_rewards(), RewardTerm("hand_state", rw.hand_state, 0.5))


def _with_planar_velocity_and_hands() -> tuple[RewardTerm, ...]:
    """Bimanual Pick: the planar root-velocity cost and hand-closure tracking."""
    return (*_with_planar_velocity(), RewardTerm("hand_state", rw.hand_state, 0.5))


def _closest_wrist(v: StepView, point: torch.Tensor) -> torch.Tensor:
    """(N,) distance from ``point`` (N, 3) to the nearer of the two wrists, m."""
    return torch.minimum(
        torch.linalg.norm(v.key_pos[:, _RIGHT_WRIST] - point, dim=-1),
        torch.linalg.norm(v.key_pos[:, _LEFT_WRIST] - point, dim=-1),
    )


def _pose(obj: SceneObject) -> np.ndarray:
    return np.r_[np.asarray(obj.pos, dtype=np.float64), np.asarray(obj.quat, dtype=np.float64)]


@dataclass(frozen=True, kw_only=True)
class ObjectTask(TaskConfig):
    """A task with scene objects; subclasses give the nominal scene and the task terms."""

    hz: float = 50.0
    goal_fraction: float = 0.5
    """Without a task instance: t_g at this fraction of the clip."""
    target_object: str | None = None
    """Object whose position is the interaction point (default: the first)."""
    terminations: tuple[TerminationTerm, ...] = field(default_factory=feet_only_terminations)
    """Ankles only for the end-effector test, as Punch (``feet_only_terminations``): with the
    wrists in it the first Deep Squat run ended 80–99 % of its episodes on a wrist height (with
    zero actions, every termination in 60 steps of 32 envs was a wrist)."""

    def nominal(self) -> tuple[SceneObject, ...]:
        """Objects at nominal poses (the first is the task object)."""
        return ()

    @property
    def command_object(self) -> str | None:
        """The task object (``target_object``, else the first nominal object)."""
        objs = self.nominal()
        return self.target_object or (objs[0].name if objs else None)

    def objects(self) -> tuple[SceneObject, ...]:
        """The nominal scene."""
        return self.nominal()

    def anchor(self, key_pos: np.ndarray, frame: int) -> np.ndarray:
        """Where the reference puts the interaction point at ``frame`` (default: right wrist)."""
        return key_pos[frame, _RIGHT_WRIST].copy()

    def episode(
        self,
        instance: TaskInstance | None,
        hand_pos: np.ndarray,
        key_pos: np.ndarray,
        rng: np.random.Generator | None,
    ) -> EpisodeTask:
        """Poses from the instance, else placed on the reference at t_g (module doc)."""
        nominal = self.nominal()
        poses = {o.name: _pose(o) for o in nominal}
        sizes: dict[str, np.ndarray] = {}
        frame = None
        if instance is not None and instance.task == self.name:
            frame = goal_frame_of(instance, self.hz)
            for obj in instance.scene.objects:
                if obj.name in poses:
                    poses[obj.name] = _pose(obj)
                    sizes[obj.name] = np.asarray(obj.size, dtype=np.float64)
        if frame is None:
            frame = int(self.goal_fraction * (len(key_pos) - 1))
            shift = self.anchor(key_pos, frame) - np.asarray(nominal[0].pos) if nominal else np.zeros(3)
            for name in poses:
                poses[name][:3] += shift
        jitter = np.zeros(3) if rng is None else rng.uniform(-1, 1, 3) * self.domain.object_pos_m
        jitter[2] = 0.0
        for name in poses:
            poses[name][:3] += jitter
        if nominal:
            name = self.target_object or nominal[0].name
            target = poses[name][:3].copy()
            if name not in {o.name for o in nominal if o.parent is None}:  # a child: nominal offset
                root = next(o for o in nominal if o.parent is None)
                target = poses[root.name][:3] + np.asarray(poses[name][:3]) - np.asarray(root.pos)
        else:
            target = self.anchor(key_pos, frame) + jitter
        return EpisodeTask(poses, target, int(frame), sizes)

    def after_goal(self, v: StepView) -> torch.Tensor:
        """(N,) bool: t ≥ t_g."""
        return v.frame >= v.goal_frame

    def hand_error(self, v: StepView) -> torch.Tensor:
        """Closest wrist to the interaction point, m, inside the window (+inf outside)."""
        d = _closest_wrist(v, v.target_pos)
        return torch.where(self.in_window(v), d, torch.full_like(d, float("inf")))

    def control_error(self, v: StepView) -> torch.Tensor:
        """Hand-to-interaction-point distance in the window."""
        return self.hand_error(v)


@dataclass(frozen=True, kw_only=True)
class PickTask(ObjectTask):
    """Pick: a cube on a table, lifted above ``height_m`` after t_g."""

    name: str = "pick"
    height_m: float = 0.95
    """h_thresh of the appendix, m."""
    min_lift_m: float = 0.03
    """The object must also be this far above where it rested (our addition: the prior's Pour cup
    rests at ~0.94 m, above the appendix's 0.65 m threshold, so height alone is no lift)."""
    object_size_m: tuple[float, float, float] = (0.08, 0.08, 0.08)
    """The prior's Pick cube."""
    table_size_m: tuple[float, float, float] = (0.5, 0.8, 0.90)
    """Depth, width, height: the prior's table top under a cube centred at the wrist's z = 0.94 m."""
    object_name: str = "cube"
    reach_sigma_m: float = 0.3
    """σ of the dense wrist-to-object kernel (shaping only), m."""
    lift_shaping_m: float = 0.1
    """Lift at which the dense lift term saturates (shaping only), m."""
    rewards: tuple[RewardTerm, ...] = field(default_factory=_with_hand_tracking)

    def nominal(self) -> tuple[SceneObject, ...]:
        """Cube on the table in front of the robot."""
        tx, ty, tz = self.table_size_m
        size = self.object_size_m
        obj = SceneObject(
            name=self.object_name,
            role=self.object_name,  # type: ignore[arg-type]
            size=size,
            pos=(0.30, -0.15, tz + size[2] / 2),
            movable=True,
        )
        near = 0.30 - size[0] / 2 - 0.02  # the prior's table-edge inset
        table = SceneObject(name="table", role="table", size=(tx, ty, tz), pos=(near + tx / 2, -0.15, tz / 2))
        return (obj, table)

    def task_reward(self, v: StepView) -> torch.Tensor:
        """r1 (1 while lifted above ``height_m`` after t_g) plus two dense terms shaping towards it.

        The appendix's r1 is an indicator a policy meets only after it has reached, grasped and
        lifted; alone it gives PPO nothing to follow. Added: a reach kernel ``exp(−d²/σ²)`` of the
        closest wrist to the object up to the end of the window around t_g, and the lift
        progress ``clip((z − z_rest) / lift_shaping_m, 0, 1)`` after t_g. Success is r1 alone.
        """
        dt = v.root_pos.dtype
        d = _closest_wrist(v, v.object_pos)
        approach = (v.frame <= v.goal_frame + round(self.window_s * self.hz)).to(dt)
        reach = torch.exp(-(d**2) / self.reach_sigma_m**2) * approach
        lift = ((v.object_pos[:, 2] - v.object_rest_pos[:, 2]) / self.lift_shaping_m).clamp(0.0, 1.0)
        return self.success(v).to(dt) + reach + lift * self.after_goal(v).to(dt)

    def success(self, v: StepView) -> torch.Tensor:
        """The object is above ``height_m`` and ``min_lift_m`` above its rest height, after t_g."""
        z = v.object_pos[:, 2]
        return (z > self.height_m) & (z > v.object_rest_pos[:, 2] + self.min_lift_m) & self.after_goal(v)


@dataclass(frozen=True, kw_only=True)
class PourTask(PickTask):
    """Pour: a cup lifted above 0.65 m after t_g."""

    name: str = "pour"
    height_m: float = 0.65
    object_size_m: tuple[float, float, float] = (0.06, 0.06, 0.10)
    table_size_m: tuple[float, float, float] = (0.5, 0.8, 0.89)
    object_name: str = "cup"


@dataclass(frozen=True, kw_only=True)
class BimanualPickTask(PickTask):
    """Bimanual (Deep Squat &) Pick: a floor box lifted above 0.65 m; planar root velocity penalised."""

    name: str = "bimanual_pick"
    height_m: float = 0.65
    object_size_m: tuple[float, float, float] = (0.25, 0.30, 0.30)
    object_name: str = "box"
    rewards: tuple[RewardTerm, ...] = field(default_factory=_with_planar_velocity_and_hands)

    def nominal(self) -> tuple[SceneObject, ...]:
        """The box on the floor ahead."""
        s = self.object_size_m
        return (SceneObject(name="box", role="box", size=s, pos=(0.45, 0.0, s[2] / 2), movable=True),)

    def anchor(self, key_pos: np.ndarray, frame: int) -> np.ndarray:
        """Between the two wrists, on the floor."""
        mid = (key_pos[frame, _RIGHT_WRIST] + key_pos[frame, _LEFT_WRIST]) / 2
        return np.r_[mid[:2], self.object_size_m[2] / 2]


@dataclass(frozen=True, kw_only=True)
class DrawerOpenTask(ObjectTask):
    """Drawer Open: the drawer travels at least 0.05 m after t_g."""

    name: str = "drawer_open"
    target_object: str | None = "handle"
    travel_m: float = 0.05
    """a_thresh of the appendix, m."""

    def nominal(self) -> tuple[SceneObject, ...]:
        """Handle (task object) on a drawer on a cabinet (prior template sizes)."""
        cabinet = SceneObject(name="cabinet", role="cabinet", size=(0.4, 0.5, 0.72), pos=(0.65, -0.25, 0.36))
        drawer = SceneObject(
            name="drawer",
            role="drawer",
            size=(0.35, 0.40, 0.15),
            pos=(0.60, -0.25, 0.65),
            parent="cabinet",
            slide=SlideJoint(axis=(-1.0, 0.0, 0.0), range_m=(0.0, 0.3)),
        )
        handle = SceneObject(
            name="handle", role="handle", size=(0.02, 0.02, 0.12), pos=(0.41, -0.25, 0.65), parent="drawer"
        )
        return (cabinet, drawer, handle)

    def anchor(self, key_pos: np.ndarray, frame: int) -> np.ndarray:
        """The cabinet goes where the right wrist grasps the handle, shifted back by the handle offset."""
        return key_pos[frame, _RIGHT_WRIST] + np.array([0.24, 0.0, -0.29])

    def task_reward(self, v: StepView) -> torch.Tensor:
        """1 while the drawer is open ≥ ``travel_m`` after t_g."""
        return self.success(v).to(v.root_pos.dtype)

    def success(self, v: StepView) -> torch.Tensor:
        """Drawer travel ≥ ``travel_m`` after t_g."""
        return (v.slide_pos >= self.travel_m) & self.after_goal(v)


@dataclass(frozen=True, kw_only=True)
class VerticalWipeTask(ObjectTask):
    """Vertical Wipe: the right wrist within λ of the target on the wall around t_g."""

    name: str = "vertical_wipe"
    reach_m: float = 0.05

    def nominal(self) -> tuple[SceneObject, ...]:
        """A wall ahead (its face is where the reference's wrist touches)."""
        return (SceneObject(name="wall", role="wall", size=(0.05, 1.2, 1.8), pos=(0.65, 0.0, 0.9)),)

    def episode(
        self,
        instance: TaskInstance | None,
        hand_pos: np.ndarray,
        key_pos: np.ndarray,
        rng: np.random.Generator | None,
    ) -> EpisodeTask:
        """Wall placed behind the reference's wrist at t_g; target = that wrist point (or the instance's)."""
        ep = super().episode(instance, hand_pos, key_pos, rng)
        target = key_pos[ep.goal_frame, _RIGHT_WRIST].copy()
        if instance is not None and instance.task == self.name:
            goals = instance.targets_of("right_wrist")
            if goals:
                target = np.asarray(goals[0].xyz[0], dtype=np.float64)
        else:
            ep.object_poses["wall"][:3] = [target[0] + 0.05, target[1], 0.9]
        return EpisodeTask(ep.object_poses, target, ep.goal_frame, ep.object_sizes)

    def task_reward(self, v: StepView) -> torch.Tensor:
        """1 while the wrist is within λ of the target in the window."""
        return self.success(v).to(v.root_pos.dtype)

    def success(self, v: StepView) -> torch.Tensor:
        """Wrist within λ of the target in the window."""
        d = torch.linalg.norm(v.key_pos[:, _RIGHT_WRIST] - v.target_pos, dim=-1)
        return (d <= self.reach_m) & self.in_window(v)


@dataclass(frozen=True, kw_only=True)
class DeepSquatTask(ObjectTask):
    """Deep Squat: the pelvis at its target height around t_g; planar root velocity penalised."""

    name: str = "deep_squat"
    height_tolerance_m: float = 0.05
    height_sigma_m: float = 0.15
    """σ of the dense pelvis-height kernel (shaping only), m: the default stance's pelvis is
    ~0.35 m above a deep-squat target, where the kernel is 0.004; at 0.1 m it is 0.64."""
    rewards: tuple[RewardTerm, ...] = field(default_factory=_with_planar_velocity)

    def episode(
        self,
        instance: TaskInstance | None,
        hand_pos: np.ndarray,
        key_pos: np.ndarray,
        rng: np.random.Generator | None,
    ) -> EpisodeTask:
        """Target = the instance's pelvis goal, else the reference's lowest pelvis point."""
        if instance is not None and instance.task == self.name:
            goals = instance.targets_of("pelvis")
            frame = goal_frame_of(instance, self.hz)
            if goals and frame is not None:
                return EpisodeTask({}, np.asarray(goals[0].xyz[0], dtype=np.float64), frame)
        frame = int(np.argmin(key_pos[:, 0, 2]))
        return EpisodeTask({}, key_pos[frame, 0].copy(), frame)

    def task_reward(self, v: StepView) -> torch.Tensor:
        """In the window: r1 (pelvis height within tolerance) plus a dense height kernel.

        The kernel ``exp(−Δz²/σ²)`` shapes towards the target height; success is r1 alone.
        """
        dz = v.root_pos[:, 2] - v.target_pos[:, 2]
        kernel = torch.exp(-(dz**2) / self.height_sigma_m**2) * self.in_window(v).to(dz.dtype)
        return self.success(v).to(dz.dtype) + kernel

    def success(self, v: StepView) -> torch.Tensor:
        """Pelvis height within ``height_tolerance_m`` of the target in the window."""
        return (torch.abs(v.root_pos[:, 2] - v.target_pos[:, 2]) <= self.height_tolerance_m) & self.in_window(
            v
        )

    def control_error(self, v: StepView) -> torch.Tensor:
        """Pelvis-to-target distance in the window."""
        d = torch.linalg.norm(v.root_pos - v.target_pos, dim=-1)
        return torch.where(self.in_window(v), d, torch.full_like(d, float("inf")))
