// Headless end-to-end check of the prior page (tests/prior/test_web.py runs it):
//   node e2e.mjs URL SCREENSHOT.png [CHROMIUM]
// Types a prompt, places one constraint, clicks Sample, waits for the 3D view to render the
// result and the robot's meshes to load, takes a screenshot, and prints one JSON line with what
// the page showed: verdicts, target labels, the robot's mesh count, the pixels its meshes cover,
// and link positions (MuJoCo world frame) at chosen frames and while the animation plays.
import { chromium } from "playwright-core";

const [url, shot, exe = "/usr/bin/chromium"] = process.argv.slice(2);

// Runs in the page (window.dreamctl, app.js): what the robot looks like and how it moves.
async function ROBOT_CHECKS(links) {
  const d = window.dreamctl;
  const robot = d.state.robot;
  if (!robot) return null;
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
  const positions = () => Object.fromEntries(links.map((n) => [n, robot.linkPosition(n)]));
  const canvas = d.renderer.domElement;
  const grab = () => {
    d.render();
    const c = document.createElement("canvas");
    c.width = canvas.width;
    c.height = canvas.height;
    const ctx = c.getContext("2d");
    ctx.drawImage(canvas, 0, 0);
    return ctx.getImageData(0, 0, c.width, c.height).data;
  };
  // Pixels the meshes cover at frame 0: the frame drawn with the robot minus the frame without it
  // (keypoints and targets hidden, so only the meshes differ), and their bounding box.
  const show = (id, on) => { document.getElementById(id).checked = on; };
  show("show-keypoints", false);
  show("show-targets", false);
  d.applyVisibility();
  d.showFrame(0);
  const withRobot = grab();
  robot.world.visible = false;
  const without = grab();
  robot.world.visible = true;
  const changed = (a, b) => {
    let n = 0, x0 = canvas.width, y0 = canvas.height, x1 = -1, y1 = -1;
    for (let i = 0; i < a.length; i += 4) {
      if (Math.abs(a[i] - b[i]) + Math.abs(a[i + 1] - b[i + 1]) + Math.abs(a[i + 2] - b[i + 2]) > 24) {
        n += 1;
        const x = (i / 4) % canvas.width, y = Math.floor(i / 4 / canvas.width);
        x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
      }
    }
    return { n, bbox: [x0, y0, x1, y1] };
  };
  const meshes = changed(withRobot, without);
  // The keypoint overlay, drawn alone (robot hidden), against nothing drawn.
  show("show-robot", false);
  show("show-keypoints", true);
  d.applyVisibility();
  const keypoints = changed(grab(), without).n;
  show("show-robot", true);
  show("show-keypoints", false);
  show("show-targets", true);
  d.applyVisibility();
  const last = d.state.frames - 1;
  const first = positions();
  d.showFrame(last);
  const end = positions();
  // Play: two readings 600 ms apart, each with the frame it showed.
  document.getElementById("play").click();
  await sleep(100);
  const playA = { frame: d.state.frame, links: positions() };
  await sleep(600);
  const playB = { frame: d.state.frame, links: positions() };
  const t = d.state.result.sample.trajectory;
  return {
    meshes: robot.meshes.length,
    meshesWithVertices: robot.meshes.filter((m) => m.geometry.attributes.position.count > 0).length,
    visible: robot.world.visible,
    canvas: [canvas.width, canvas.height],
    covered: meshes.n,
    bbox: meshes.bbox,
    keypointPixels: keypoints,
    frames: { 0: first, [last]: end },
    playA,
    playB,
    trajectory: { root_pos: t.root_pos, root_quat: t.root_quat, joint_pos: t.joint_pos },
  };
}
const browser = await chromium.launch({
  executablePath: exe,
  args: ["--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"],
});
let code = 0;
try {
  const page = await browser.newPage({ viewport: { width: 1280, height: 800 } });
  const logs = [];
  page.on("console", (m) => logs.push(`${m.type()}: ${m.text()}`));
  page.on("pageerror", (e) => logs.push(`pageerror: ${e.message}`));
  await page.goto(url);
  await page.waitForSelector("body[data-state=ready]", { timeout: 60000 });
  await page.fill("#text", "a person punches with the right wrist");
  await page.fill("#length", "3");
  const row = page.locator("#constraints tbody tr").first();
  await row.locator("select").selectOption("right_wrist");
  const inputs = row.locator("input");
  await inputs.nth(0).fill("30");
  await inputs.nth(1).fill("0.45");
  await inputs.nth(2).fill("-0.1");
  await inputs.nth(3).fill("1.0");
  await page.click("#sample");
  await page.waitForSelector("body[data-state=rendered], body[data-state=error]", { timeout: 180000 });
  await page.waitForSelector("body[data-robot=loaded], body[data-robot=error]", { timeout: 180000 });
  await page.waitForTimeout(500);  // a few animation frames
  await page.screenshot({ path: shot });
  const robot = await page.evaluate(ROBOT_CHECKS, ["pelvis", "torso_link", "right_wrist_yaw_link", "left_ankle_roll_link"]);
  const out = await page.evaluate(() => ({
    state: document.body.dataset.state,
    frames: Number(document.body.dataset.frames || 0),
    status: document.getElementById("status").textContent,
    verdicts: [...document.querySelectorAll("#verdicts li")].map((li) => li.textContent),
    download: !document.getElementById("download").disabled,
    robotState: document.body.dataset.robot,
    labels: [...document.querySelectorAll(".target-label")].map((e) => e.textContent),
    sample: (({ trajectory, keypoints, features, ...rest }) => rest)(window.dreamctl.state.result.sample),
  }));
  out.robot = robot;
  out.logs = logs;
  console.log(JSON.stringify(out));
  if (out.state !== "rendered") code = 1;
} catch (err) {
  console.error(String(err));
  code = 2;
} finally {
  await browser.close();
}
process.exit(code);
