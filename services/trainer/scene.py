"""The training model: the Menagerie G1 in a task scene, PD servos, tracking sensors, hand welds.

Built once per task with ``MjSpec`` (``protos.embodiment.load_spec``), then copied per
environment so that domain randomisation can edit each copy (friction, masses, centres of mass).

- **Physics**: the shared G1 scene of ``services.common.g1_scene`` (the sim robot's too): its
  timestep, and waist roll and pitch locked at 0 by active ``joint`` equalities (``lock_eq``).
- **Actuators**: the MJCF's position actuators become the PD law of ``protos.policy`` at the
  physics rate, ``tau = kp (q* − q) − kd dq`` with the armature-derived gains of
  ``protos.embodiment.g1()``; effort limits stay the joints' ``actuatorfrcrange``. ``ctrl`` is
  the joint target q*, unclamped (the gateway's safety layer clamps on the robot). The locked
  waist joints' actuators have zero gain: 27 joints are driven.
- **Objects**: a task's :class:`protos.tasks.SceneObject` boxes. Fixed root objects are mocap
  bodies (their pose is a per-episode input, no recompilation); movable ones have a free joint;
  an articulated one (the drawer) a slide joint under its parent.
- **Sensors**: ``framepos`` of the tracked key bodies and ``framelinvel`` of the feet, read by
  the rewards (one physics step stale, as MuJoCo evaluates sensors before integrating).
- **Hands**: one inactive weld per (hand, graspable object); the env activates it when a closed
  hand is near the object (``eq_active`` is a rollout input, its relative pose a model field).
  A rollout's ``eq_active`` input covers every equality: it must keep the waist locks on
  (``model.eq_active0`` is 1 for the locks, 0 for the welds).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from protos.embodiment import JOINT_NAMES, g1
from protos.tasks import SceneObject
from services.common.g1_scene import PHYSICS_DT, load_g1_scene_spec, lock_equalities, locked_actuators

__all__ = [
    "FEET",
    "HANDS",
    "KEY_BODIES",
    "MOVABLE_OBJECT_MASS_KG",
    "SceneModel",
    "build_scene_model",
]

KEY_BODIES: tuple[str, ...] = (
    "pelvis",
    "torso_link",
    "left_knee_link",
    "right_knee_link",
    "left_ankle_roll_link",
    "right_ankle_roll_link",
    "left_shoulder_roll_link",
    "right_shoulder_roll_link",
    "left_elbow_link",
    "right_elbow_link",
    "left_wrist_yaw_link",
    "right_wrist_yaw_link",
)
"""Bodies whose positions the tracking reward compares with the reference (BeyondMimic's G1
set: pelvis, torso, knees, ankles, shoulders, elbows, wrists)."""
FEET: tuple[str, ...] = ("left_ankle_roll_link", "right_ankle_roll_link")
"""Foot bodies (foot slip, end-effector terminations)."""
HANDS: tuple[str, ...] = ("left_rubber_hand", "right_rubber_hand")
"""Hand sites (attachment distance, wrist task rewards), left then right."""
_HAND_BODIES = ("left_wrist_yaw_link", "right_wrist_yaw_link")
MOVABLE_OBJECT_MASS_KG = 0.3
"""Mass of every movable object (cube, box), kg, whatever its size: a light object the G1's
hands lift (the prior's task instances give sizes, not masses). Fixed and articulated objects
get MuJoCo's default density (``g1_scene.DEFAULT_DENSITY``)."""


@dataclass(frozen=True)
class SceneModel:
    """A compiled training model and the indices the env reads.

    Attributes:
        model: The compiled model (copy it per env).
        qpos_adr: (29,) qpos addresses of ``JOINT_NAMES``.
        qvel_adr: (29,) dof addresses of ``JOINT_NAMES``.
        actuator: (29,) actuator ids of ``JOINT_NAMES`` (``ctrl`` order).
        key_pos: (len(KEY_BODIES), 3) sensordata addresses of the key-body positions.
        foot_vel: (2, 3) sensordata addresses of the foot linear velocities.
        hand_pos: (2, 3) sensordata addresses of the hand site positions.
        objects: Scene objects in model order.
        mocap_of: Object name → mocap index (fixed root objects).
        free_qpos_of: Object name → qpos address of its free joint (movable objects).
        slide_qpos_of: Object name → qpos address of its slide joint (articulated objects).
        weld_of: (hand index, object name) → equality id.
        object_body_of: Object name → body id.
        object_mass_of: Object name → its configured mass, kg (None: density × volume).
        lock_eq: (2,) equality ids of the waist locks (active in ``eq_active0``; keep them on).
    """

    model: mujoco.MjModel
    qpos_adr: np.ndarray
    qvel_adr: np.ndarray
    actuator: np.ndarray
    key_pos: np.ndarray
    foot_vel: np.ndarray
    hand_pos: np.ndarray
    objects: tuple[SceneObject, ...]
    mocap_of: dict[str, int]
    free_qpos_of: dict[str, int]
    slide_qpos_of: dict[str, int]
    weld_of: dict[tuple[int, str], int]
    object_body_of: dict[str, int]
    object_mass_of: dict[str, float | None]
    lock_eq: np.ndarray


def _add_object(spec: mujoco.MjSpec, obj: SceneObject) -> None:
    parent = spec.worldbody if obj.parent is None else spec.body(obj.parent)
    fixed_root = obj.parent is None and not obj.movable
    pos = list(obj.pos)
    if obj.parent is not None:  # children are given in the start frame too: make relative
        par = spec.body(obj.parent)
        pos = list(np.asarray(obj.pos) - np.asarray(par.pos))
    body = parent.add_body(name=obj.name, pos=pos, quat=list(obj.quat), mocap=fixed_root)
    if obj.movable:
        body.add_freejoint(name=f"{obj.name}_free")
    elif obj.slide is not None:
        body.add_joint(
            name=f"{obj.name}_slide",
            type=mujoco.mjtJoint.mjJNT_SLIDE,
            axis=list(obj.slide.axis),
            range=list(obj.slide.range_m),
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            damping=5.0,
        )
    geom = body.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(np.asarray(obj.size) / 2.0),
        rgba=[0.8, 0.5, 0.2, 1.0] if obj.collides else [1.0, 0.2, 0.2, 0.5],
    )
    if obj.movable:
        geom.mass = MOVABLE_OBJECT_MASS_KG
    if not obj.collides:
        geom.contype, geom.conaffinity = 0, 0


def _strip_visuals(spec: mujoco.MjSpec) -> None:
    """Drop visual meshes and textures: they are ~80 MB per model copy and never collide."""
    for geom in list(spec.geoms):
        if geom.type == mujoco.mjtGeom.mjGEOM_MESH:
            spec.delete(geom)
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    for material in spec.materials:
        material.textures = [""] * len(material.textures)
    for texture in list(spec.textures):
        spec.delete(texture)


def build_scene_model(objects: Sequence[SceneObject], physics_dt: float = PHYSICS_DT) -> SceneModel:
    """Compile the G1 with ``objects`` at timestep ``physics_dt`` (module doc for what is added)."""
    spec = load_g1_scene_spec(physics_dt)
    for key in list(spec.keys):  # keyframes would not match the added object joints
        spec.delete(key)
    _strip_visuals(spec)
    for obj in objects:
        _add_object(spec, obj)
    for body in KEY_BODIES:
        spec.add_sensor(
            name=f"pos_{body}",
            type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
            objtype=mujoco.mjtObj.mjOBJ_XBODY,
            objname=body,
        )
    for body in FEET:
        spec.add_sensor(
            name=f"vel_{body}",
            type=mujoco.mjtSensor.mjSENS_FRAMELINVEL,
            objtype=mujoco.mjtObj.mjOBJ_XBODY,
            objname=body,
        )
    for site in HANDS:
        spec.add_sensor(
            name=f"pos_{site}",
            type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
            objtype=mujoco.mjtObj.mjOBJ_SITE,
            objname=site,
        )
    graspable = [o.name for o in objects if o.movable]
    for h, hand_body in enumerate(_HAND_BODIES):
        for name in graspable:
            spec.add_equality(
                name=f"weld_{h}_{name}",
                type=mujoco.mjtEq.mjEQ_WELD,
                objtype=mujoco.mjtObj.mjOBJ_BODY,
                name1=hand_body,
                name2=name,
                active=False,
            )
    model = spec.compile()
    robot = g1()
    act = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in JOINT_NAMES])
    model.actuator_gainprm[act, :] = 0.0
    model.actuator_gainprm[act, 0] = robot.kp
    model.actuator_biasprm[act, :] = 0.0
    model.actuator_biasprm[act, 1] = -robot.kp
    model.actuator_biasprm[act, 2] = -robot.kd
    model.actuator_ctrllimited[act] = 0
    locked = locked_actuators(model)
    model.actuator_gainprm[locked, :] = 0.0
    model.actuator_biasprm[locked, :] = 0.0
    jids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]

    def sensor(name: str) -> np.ndarray:
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
        return int(model.sensor_adr[sid]) + np.arange(int(model.sensor_dim[sid]))

    def joint_qpos(name: str) -> int:
        return int(model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)])

    body_id = {o.name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, o.name) for o in objects}
    return SceneModel(
        model=model,
        qpos_adr=model.jnt_qposadr[jids].copy(),
        qvel_adr=model.jnt_dofadr[jids].copy(),
        actuator=act,
        key_pos=np.stack([sensor(f"pos_{b}") for b in KEY_BODIES]),
        foot_vel=np.stack([sensor(f"vel_{b}") for b in FEET]),
        hand_pos=np.stack([sensor(f"pos_{s}") for s in HANDS]),
        objects=tuple(objects),
        mocap_of={n: int(model.body_mocapid[b]) for n, b in body_id.items() if model.body_mocapid[b] >= 0},
        free_qpos_of={o.name: joint_qpos(f"{o.name}_free") for o in objects if o.movable},
        slide_qpos_of={o.name: joint_qpos(f"{o.name}_slide") for o in objects if o.slide is not None},
        weld_of={
            (h, n): mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"weld_{h}_{n}")
            for h in range(2)
            for n in graspable
        },
        object_body_of=body_id,
        object_mass_of={o.name: MOVABLE_OBJECT_MASS_KG if o.movable else None for o in objects},
        lock_eq=lock_equalities(model),
    )
