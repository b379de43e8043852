// The G1 drawn from GET /v1/robot (protos/api_robot.py): body tree, hinge joints, STL meshes.
// Everything inside `robot.world` is in MuJoCo's frame (z up, m); `world` itself turns that into
// three.js's y-up frame, (x, y, z) → (x, z, −y), as the page's toThree() does for points.
import * as THREE from "three";
import { STLLoader } from "three/addons/loaders/STLLoader.js";

// MuJoCo quaternions are w, x, y, z; three.js's are x, y, z, w.
const quatOf = ([w, x, y, z]) => new THREE.Quaternion(x, y, z, w);

export class Robot {
  constructor(description, geometries) {
    this.description = description;
    this.world = new THREE.Group();
    this.world.name = "robot";
    this.world.rotation.x = -Math.PI / 2;
    this.bodies = new Map(); // name → { base, pivots, frame }
    this.joints = []; // { pivot, axis, index }
    this.meshes = [];
    const materials = new Map();
    const material = (rgba) => {
      const key = rgba.join(",");
      if (!materials.has(key)) {
        materials.set(key, new THREE.MeshStandardMaterial({
          color: new THREE.Color(rgba[0], rgba[1], rgba[2]),
          opacity: rgba[3], transparent: rgba[3] < 1, metalness: 0.2, roughness: 0.6,
        }));
      }
      return materials.get(key);
    };
    const frames = [];
    for (const body of description.bodies) {
      // base: the body at zero joint angles in its parent; then, per hinge, T(pos)·R(axis, q)·T(−pos).
      const base = new THREE.Group();
      base.name = body.name;
      base.position.set(...body.pos);
      base.quaternion.copy(quatOf(body.quat));
      (body.parent < 0 ? this.world : frames[body.parent]).add(base);
      let frame = base;
      for (const j of body.joints) {
        const pivot = new THREE.Group();
        pivot.position.set(...j.pos);
        const back = new THREE.Group();
        back.position.set(-j.pos[0], -j.pos[1], -j.pos[2]);
        frame.add(pivot);
        pivot.add(back);
        this.joints.push({ pivot, axis: new THREE.Vector3(...j.axis).normalize(), index: j.index });
        frame = back;
      }
      for (const m of body.meshes) {
        const mesh = new THREE.Mesh(geometries.get(m.file), material(m.rgba));
        mesh.name = `${body.name}/${m.file}`;
        mesh.position.set(...m.pos);
        mesh.quaternion.copy(quatOf(m.quat));
        mesh.scale.set(...m.scale);
        frame.add(mesh);
        this.meshes.push(mesh);
      }
      frames.push(frame);
      this.bodies.set(body.name, { base, frame, free: body.free });
    }
    this.free = description.bodies.filter((b) => b.free).map((b) => this.bodies.get(b.name).base);
  }

  /** Pose the robot: rootPos (3), rootQuat (4, w x y z), jointPos (29, JOINT_NAMES order). */
  setPose(rootPos, rootQuat, jointPos) {
    for (const base of this.free) {
      base.position.set(...rootPos);
      base.quaternion.copy(quatOf(rootQuat)).normalize();
    }
    for (const j of this.joints) j.pivot.quaternion.setFromAxisAngle(j.axis, jointPos[j.index]);
  }

  /** A body's origin in MuJoCo's world frame, [x, y, z] m. */
  linkPosition(name) {
    const b = this.bodies.get(name);
    if (!b) throw new Error(`no body ${name}`);
    this.world.updateMatrixWorld(true);
    const p = b.frame.getWorldPosition(new THREE.Vector3());
    return this.world.worldToLocal(p).toArray();
  }
}

/** Fetch the description and every mesh it names; resolve to a Robot. */
export async function loadRobot(url = "/v1/robot") {
  const r = await fetch(url);
  if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
  const description = await r.json();
  const files = [...new Set(description.bodies.flatMap((b) => b.meshes.map((m) => m.file)))];
  const loader = new STLLoader();
  const loaded = await Promise.all(
    files.map((f) => loader.loadAsync(`${url}/meshes/${encodeURIComponent(f)}`).then((g) => [f, g])),
  );
  return new Robot(description, new Map(loaded));
}
