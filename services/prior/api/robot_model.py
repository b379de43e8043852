"""The G1 robot description the prior server's page draws, read from MuJoCo's compiled model.

``describe_robot`` turns a compiled ``MjModel`` of the Menagerie ``g1.xml`` (visual meshes) into a
``protos.api_robot.RobotDescription``: the body tree, the hinge joints in ``JOINT_NAMES`` order and
the visual mesh geoms. MuJoCo re-centres a mesh's vertices on its inertial frame when it compiles
(``mesh_pos``, ``mesh_quat``) and moves the geom to match; a viewer loads the STL files as stored,
so each mesh's pose here is that of the file's own vertex frame: ``T_body_file = T_body_geom ·
T(mesh_pos, mesh_quat)⁻¹``. ``g1_robot`` builds it once per process with the mesh files it may serve.
"""

from __future__ import annotations

import functools
import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from protos.api_robot import RobotBody, RobotDescription, RobotJoint, RobotMesh
from protos.embodiment import JOINT_NAMES, load_model
from protos.rotations import mat_to_quat_np, quat_to_mat_np

if TYPE_CHECKING:
    import mujoco

__all__ = ["MESH_FILE_PATTERN", "VISUAL_GEOM_GROUP", "RobotModel", "describe_robot", "g1_robot"]

VISUAL_GEOM_GROUP = 2
"""Geom group of the visual meshes: the ``visual`` default class of Menagerie's ``g1.xml`` sets
``group="2"`` (its collision copies are group 3)."""
MESH_FILE_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.\-]{0,99}\.(STL|stl)$"
"""What a mesh file name may look like: one path component, no leading dot, STL extension."""

_FREE, _HINGE = 0, 3  # mujoco.mjtJoint.mjJNT_FREE, mjJNT_HINGE
_MESH = 7  # mujoco.mjtGeom.mjGEOM_MESH


def _vec(a: np.ndarray) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def _quat(a: np.ndarray) -> tuple[float, float, float, float]:
    q = a / np.linalg.norm(a)
    if q[0] < 0:
        q = -q
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _mesh_path(model: mujoco.MjModel, mesh_id: int) -> Path:
    start = int(model.mesh_pathadr[mesh_id])
    if start < 0:
        raise ValueError(f"mesh {model.mesh(mesh_id).name!r} has no file (an inline mesh)")
    return Path(model.paths[start:].split(b"\0", 1)[0].decode())


def _mesh(model: mujoco.MjModel, geom: int) -> tuple[RobotMesh, Path]:
    """A visual mesh geom as the pose of its STL's vertex frame in the body frame."""
    mesh_id = int(model.geom_dataid[geom])
    r_body_geom = quat_to_mat_np(np.asarray(model.geom_quat[geom]))
    r_file_geom = quat_to_mat_np(np.asarray(model.mesh_quat[mesh_id]))  # geom axes in the file frame
    r_body_file = r_body_geom @ r_file_geom.T
    p_body_file = model.geom_pos[geom] - r_body_file @ model.mesh_pos[mesh_id]
    mat = int(model.geom_matid[geom])
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[geom]
    path = _mesh_path(model, mesh_id)
    mesh = RobotMesh(
        file=path.name,
        pos=_vec(p_body_file),
        quat=_quat(mat_to_quat_np(r_body_file)),
        scale=_vec(model.mesh_scale[mesh_id]),
        rgba=(float(rgba[0]), float(rgba[1]), float(rgba[2]), float(rgba[3])),
    )
    return mesh, path


def describe_robot(model: mujoco.MjModel) -> tuple[RobotDescription, dict[str, Path]]:
    """The kinematic tree and visual meshes of a compiled G1 model.

    Args:
        model: A compiled MJCF whose actuated joints are exactly ``JOINT_NAMES`` (hinges), with at
            most one free joint, on the root body; visual geoms are meshes of ``VISUAL_GEOM_GROUP``.

    Returns:
        The description and the mesh files it names (file name → path on disk).

    Raises:
        ValueError: The model has other joint types, other hinge joints than ``JOINT_NAMES``, an
            inline mesh, or two mesh files of one name in different places.
    """
    hinges = {model.joint(j).name for j in range(model.njnt) if model.jnt_type[j] == _HINGE}
    if hinges != set(JOINT_NAMES):
        raise ValueError(
            f"model hinge joints differ from JOINT_NAMES: missing {sorted(set(JOINT_NAMES) - hinges)}, "
            f"extra {sorted(hinges - set(JOINT_NAMES))}"
        )
    files: dict[str, Path] = {}
    meshes: dict[int, list[RobotMesh]] = {}
    for g in range(model.ngeom):
        if model.geom_type[g] != _MESH or model.geom_group[g] != VISUAL_GEOM_GROUP:
            continue
        mesh, path = _mesh(model, g)
        if not re.match(MESH_FILE_PATTERN, mesh.file):
            raise ValueError(f"mesh file name {mesh.file!r} does not match {MESH_FILE_PATTERN}")
        if files.setdefault(mesh.file, path) != path:
            raise ValueError(f"two mesh files named {mesh.file!r}: {files[mesh.file]} and {path}")
        meshes.setdefault(int(model.geom_bodyid[g]), []).append(mesh)
    bodies: list[RobotBody] = []
    for b in range(1, model.nbody):  # body 0 is the world; MuJoCo lists parents first
        joints: list[RobotJoint] = []
        free = False
        for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]):
            kind = int(model.jnt_type[j])
            if kind == _FREE and model.body_parentid[b] == 0 and not joints:
                free = True
            elif kind == _HINGE:
                name = model.joint(j).name
                joints.append(
                    RobotJoint(
                        name=name,
                        index=JOINT_NAMES.index(name),
                        axis=_vec(model.jnt_axis[j]),
                        pos=_vec(model.jnt_pos[j]),
                    )
                )
            else:
                raise ValueError(f"joint {model.joint(j).name!r} of type {kind} is not supported")
        bodies.append(
            RobotBody(
                name=model.body(b).name,
                parent=int(model.body_parentid[b]) - 1,
                pos=_vec(model.body_pos[b]),
                quat=_quat(model.body_quat[b]),
                free=free,
                joints=joints,
                meshes=meshes.get(b, []),
            )
        )
    return RobotDescription(
        model=model.names.split(b"\0", 1)[0].decode(), joint_names=list(JOINT_NAMES), bodies=bodies
    ), files


def _etag(data: bytes) -> str:
    return '"' + hashlib.sha256(data).hexdigest()[:32] + '"'


@dataclass
class RobotModel:
    """The served G1 description and mesh files, with their ETags.

    Attributes:
        description: The tree and meshes.
        body: ``description`` as the JSON bytes the route sends.
        etag: Strong ETag of ``body``.
        mesh_files: Mesh file name → path; the only files the mesh route serves.
    """

    description: RobotDescription
    body: bytes
    etag: str
    mesh_files: dict[str, Path]
    _mesh_etags: dict[str, str] = field(default_factory=dict)

    def mesh_etag(self, name: str) -> str:
        """Strong ETag of a mesh file (its content's hash, computed once)."""
        if name not in self._mesh_etags:
            self._mesh_etags[name] = _etag(self.mesh_files[name].read_bytes())
        return self._mesh_etags[name]


@functools.cache
def g1_robot() -> RobotModel:
    """The Menagerie G1 with visual meshes (``protos.embodiment.load_model("mesh")``), built once."""
    description, files = describe_robot(load_model("mesh"))
    body = description.model_dump_json(by_alias=True).encode()
    return RobotModel(description=description, body=body, etag=_etag(body), mesh_files=files)
