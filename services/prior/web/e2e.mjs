// Headless end-to-end check of the prior page (tests/prior/test_web.py runs it):
//   node e2e.mjs URL SCREENSHOT.png [CHROMIUM]
// Types a prompt, places one constraint, clicks Sample, waits for the 3D view to render the
// result, takes a screenshot, and prints one JSON line with what the page showed.
import { chromium } from "playwright-core";

const [url, shot, exe = "/usr/bin/chromium"] = process.argv.slice(2);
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
  await page.waitForTimeout(500);  // a few animation frames
  await page.screenshot({ path: shot });
  const out = await page.evaluate(() => ({
    state: document.body.dataset.state,
    frames: Number(document.body.dataset.frames || 0),
    status: document.getElementById("status").textContent,
    verdicts: [...document.querySelectorAll("#verdicts li")].map((li) => li.textContent),
    download: !document.getElementById("download").disabled,
  }));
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
