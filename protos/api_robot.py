"""HTTP schema of the robot description the prior server's page draws (``GET /v1/robot``).

The G1 as a kinematic tree with visual meshes, read from MuJoCo's compiled Menagerie ``g1.xml``
(``services.prior.api.robot_model``). Frames follow MuJoCo: z up, metres, quaternions w, x, y, z. A
body's pose in its parent's frame at zero joint angles is ``(pos, quat)``; each hinge joint then
rotates the body about ``axis`` (body frame) through the point ``pos`` (body frame) by the angle
``joint_pos[index]`` of a trajectory (``JOINT_NAMES`` order). The ``free`` body (the pelvis) is
placed in the world by a trajectory's ``root_pos`` and ``root_quat`` instead. A mesh's ``pos``,
``quat`` and ``scale`` place the vertices of its STL file, as stored (served at
``GET /v1/robot/meshes/{file}``), in its body's frame: ``x_body = R(quat) (scale * v) + pos``.
So, with ``T`` a rigid transform::

    T_world_body = T_world_parent · T(pos, quat) · T(joint.pos) · R(joint.axis, q) · T(-joint.pos)
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["ROBOT_DESCRIPTION_SCHEMA", "RobotBody", "RobotDescription", "RobotJoint", "RobotMesh"]

RobotDescriptionSchema = Literal["dreamctl.robot_description/1"]
ROBOT_DESCRIPTION_SCHEMA: RobotDescriptionSchema = "dreamctl.robot_description/1"
"""Schema tag of :class:`RobotDescription`."""

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class RobotJoint(BaseModel):
    """One hinge joint of a body."""

    name: str
    """Joint name (one of ``protos.embodiment.JOINT_NAMES``)."""
    index: int
    """Index of its angle in a trajectory's ``joint_pos`` rows (``JOINT_NAMES`` order)."""
    axis: Vec3
    """Unit rotation axis in the body frame."""
    pos: Vec3
    """Point on the axis in the body frame, m."""


class RobotMesh(BaseModel):
    """One visual mesh geom of a body."""

    file: str
    """STL file name, as served at ``/v1/robot/meshes/{file}``."""
    pos: Vec3
    """Origin of the STL's vertex frame in the body frame, m."""
    quat: Quat
    """Orientation of the STL's vertex frame in the body frame, w x y z."""
    scale: Vec3
    """Per-axis scale applied to the STL's vertices before ``quat`` and ``pos``."""
    rgba: tuple[float, float, float, float]
    """Colour (of the geom's material when it has one), 0..1."""


class RobotBody(BaseModel):
    """One body of the tree; bodies are listed parents first."""

    name: str
    """MJCF body name."""
    parent: int
    """Index of the parent body in ``bodies``; -1 for a child of the world."""
    pos: Vec3
    """Position in the parent's frame at zero joint angles, m."""
    quat: Quat
    """Orientation in the parent's frame at zero joint angles, w x y z."""
    free: bool
    """Placed in the world by ``root_pos``/``root_quat`` (a free joint), not by ``pos``/``quat``."""
    joints: list[RobotJoint]
    """Hinge joints, applied in order after ``pos``/``quat``."""
    meshes: list[RobotMesh]
    """Visual meshes rigidly attached to the body."""


class RobotDescription(BaseModel):
    """Answer of ``GET /v1/robot``: what a viewer needs to draw the G1 from a trajectory."""

    model_config = ConfigDict(populate_by_name=True)

    schema_: RobotDescriptionSchema = Field(default=ROBOT_DESCRIPTION_SCHEMA, alias="schema")
    """:data:`ROBOT_DESCRIPTION_SCHEMA`."""
    model: str
    """MJCF model name."""
    joint_names: list[str]
    """The 29 actuated joints in trajectory order (``protos.embodiment.JOINT_NAMES``)."""
    bodies: list[RobotBody]
    """The tree, parents before children."""
