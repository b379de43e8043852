"""The robot description the page draws (``services.prior.api.robot_model``) and its routes.

The reference is MuJoCo itself: the JSON tree, walked in numpy the way ``web/static/robot.js`` walks
it, must put every body and every vertex of every STL file (as served) where ``mj_kinematics`` puts
them for the same pose. Routes run on the real prior app (``TestClient``: httpx on the ASGI app).
"""

from __future__ import annotations

import json
from collections.abc import Iterator

import mujoco
import numpy as np
import pytest
from fastapi.testclient import TestClient

from protos.api_robot import ROBOT_DESCRIPTION_SCHEMA
from protos.embodiment import JOINT_NAMES, g1, load_model
from protos.rotations import quat_to_mat_np
from services.prior.api.app import create_app
from services.prior.api.robot_model import VISUAL_GEOM_GROUP, describe_robot, g1_robot
from tests.prior.server_env import settings_for

TOKEN = "k" * 32


def stl_vertices(data: bytes) -> np.ndarray:
    """(3·n, 3) float32 vertices of a binary STL, in file order."""
    (n,) = np.frombuffer(data, np.uint32, 1, 80)
    assert len(data) == 84 + 50 * int(n), "not a binary STL"
    rec = np.frombuffer(data, np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]), int(n), 84)
    return rec["v"].reshape(-1, 3)


def unique_in_order(v: np.ndarray) -> np.ndarray:
    """Distinct rows in order of first appearance (MuJoCo's vertex de-duplication keeps that order)."""
    _, first = np.unique(v, axis=0, return_index=True)
    return v[np.sort(first)].astype(np.float64)


def axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` rad about the unit ``axis``."""
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def json_fk(
    desc: dict, root_pos: np.ndarray, root_quat: np.ndarray, q: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(R_world_body, p_world_body)`` of every body, walking the JSON tree as robot.js does."""
    out: list[tuple[np.ndarray, np.ndarray]] = []
    for body in desc["bodies"]:
        if body["free"]:
            R, p = quat_to_mat_np(root_quat), np.asarray(root_pos, float)
        else:
            R_parent, p_parent = out[body["parent"]] if body["parent"] >= 0 else (np.eye(3), np.zeros(3))
            R = R_parent @ quat_to_mat_np(np.asarray(body["quat"]))
            p = p_parent + R_parent @ np.asarray(body["pos"])
        for j in body["joints"]:
            c = np.asarray(j["pos"])
            Rj = axis_angle(np.asarray(j["axis"]), float(q[j["index"]]))
            p = p + R @ (c - Rj @ c)
            R = R @ Rj
        out.append((R, p))
    return out


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return load_model("mesh")


def test_joint_order_and_tree(model: mujoco.MjModel) -> None:
    desc = g1_robot().description
    assert desc.joint_names == list(JOINT_NAMES)
    joints = [j for b in desc.bodies for j in b.joints]
    assert sorted(j.index for j in joints) == list(range(len(JOINT_NAMES)))
    assert all(JOINT_NAMES[j.index] == j.name for j in joints)
    assert [b.name for b in desc.bodies if b.free] == ["pelvis"]
    assert all(b.parent < i for i, b in enumerate(desc.bodies))
    visual = [g for g in range(model.ngeom) if model.geom_group[g] == VISUAL_GEOM_GROUP]
    assert sum(len(b.meshes) for b in desc.bodies) == len(visual) == 35


def test_json_tree_matches_mujoco_fk_for_bodies_and_mesh_vertices(model: mujoco.MjModel) -> None:
    robot = g1_robot()
    desc = json.loads(robot.body)  # the wire form the page reads
    assert desc["schema"] == ROBOT_DESCRIPTION_SCHEMA
    rng = np.random.default_rng(0)
    emb = g1()
    q = rng.uniform(emb.pos_lower, emb.pos_upper)
    root_pos = np.array([0.3, -0.2, 0.75])
    root_quat = rng.normal(size=4)
    root_quat /= np.linalg.norm(root_quat)

    data = mujoco.MjData(model)
    data.qpos[:3], data.qpos[3:7] = root_pos, root_quat
    for i, name in enumerate(JOINT_NAMES):
        data.qpos[model.joint(name).qposadr[0]] = q[i]
    mujoco.mj_kinematics(model, data)

    poses = json_fk(desc, root_pos, root_quat, q)
    for i, body in enumerate(desc["bodies"]):
        R, p = poses[i]
        np.testing.assert_allclose(p, data.body(body["name"]).xpos, atol=1e-9, err_msg=body["name"])
        np.testing.assert_allclose(R, data.body(body["name"]).xmat.reshape(3, 3), atol=1e-9)

    checked = 0
    for i, body in enumerate(desc["bodies"]):
        R, p = poses[i]
        bid = model.body(body["name"]).id
        geoms = [
            g
            for g in range(model.ngeom)
            if model.geom_bodyid[g] == bid
            and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
            and model.geom_group[g] == VISUAL_GEOM_GROUP
        ]
        assert len(geoms) == len(body["meshes"])
        for g, mesh in zip(geoms, body["meshes"], strict=True):
            raw = unique_in_order(stl_vertices(robot.mesh_files[mesh["file"]].read_bytes()))
            file_in_body = raw * np.asarray(mesh["scale"]) @ quat_to_mat_np(
                np.asarray(mesh["quat"])
            ).T + np.asarray(mesh["pos"])
            ours = file_in_body @ R.T + p
            mid = model.geom_dataid[g]
            verts = model.mesh_vert[
                model.mesh_vertadr[mid] : model.mesh_vertadr[mid] + model.mesh_vertnum[mid]
            ]
            theirs = verts @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
            assert ours.shape == theirs.shape, mesh["file"]
            np.testing.assert_allclose(ours, theirs, atol=1e-6, err_msg=mesh["file"])
            checked += 1
    assert checked == 35


def test_describe_refuses_a_model_with_other_joints() -> None:
    spec = mujoco.MjSpec.from_string(
        '<mujoco><worldbody><body name="b"><joint name="slide" type="slide"/>'
        '<geom size="0.1"/></body></worldbody></mujoco>'
    )
    with pytest.raises(ValueError, match="hinge joints differ from JOINT_NAMES"):
        describe_robot(spec.compile())


@pytest.fixture(scope="module")
def http(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The prior app (no checkpoint, a token set) behind httpx's ASGI transport, lifespan running."""
    home = tmp_path_factory.mktemp("prior-robot")
    with TestClient(create_app(settings_for(home, None, api_token=TOKEN))) as c:
        yield c


def test_robot_route_serves_the_description_with_an_etag(http: TestClient) -> None:
    r = http.get("/v1/robot")  # a GET needs no token
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert r.json()["joint_names"] == list(JOINT_NAMES)
    etag = r.headers["etag"]
    again = http.get("/v1/robot", headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == etag
    other = http.get("/v1/robot", headers={"If-None-Match": '"stale"'})
    assert other.status_code == 200


def test_mesh_route_serves_the_model_files_only(http: TestClient) -> None:
    robot = g1_robot()
    r = http.get("/v1/robot/meshes/pelvis.STL")
    assert r.status_code == 200 and r.headers["content-type"] == "model/stl"
    assert r.content == robot.mesh_files["pelvis.STL"].read_bytes()
    etag = r.headers["etag"]
    assert (http.get("/v1/robot/meshes/pelvis.STL", headers={"If-None-Match": etag})).status_code == 304
    # A hand mesh lies in the same directory but g1.xml does not use it: not served.
    assert (robot.mesh_files["pelvis.STL"].parent / "left_hand_palm_link.STL").is_file()
    unknown = http.get("/v1/robot/meshes/left_hand_palm_link.STL")
    assert unknown.status_code == 404 and unknown.json()["error"]["field"] == "file"
    bad = http.get("/v1/robot/meshes/g1.xml")
    assert bad.status_code == 422 and "file" in bad.text
    for path in ["/v1/robot/meshes/..%2Fg1.xml", "/v1/robot/meshes/../g1.xml", "/v1/robot/meshes/.STL"]:
        assert (http.get(path)).status_code in (404, 422), path
