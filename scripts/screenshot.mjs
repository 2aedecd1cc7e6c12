// Opens the web viewer at argv[2] in headless Chromium (Debian's, through
// playwright-core) and saves one screenshot per tab of the default layout
// to `${argv[3]}-<tab>.png`, as the viewer opens the recording (no click
// but the tab's); with argv[4] = "frames", also each tab with data on the
// step timeline at its first and middle step (`-first.png`, `-middle.png`;
// the Rollouts tab's steps are 1 … L, the Denoising tab's −N … 0).
//
// The viewer draws everything on a canvas (egui), so a tab is clicked by
// its position. What it shows is read through its own WebHandle: the page
// is given the handle the page's script makes (`window.__pdHandle`), the
// only change to the served viewer. It fails when the viewer does not open
// on the `step` timeline, or has not loaded the recording in time.
import { createRequire } from "node:module";
const require = createRequire(import.meta.url);
const { chromium } = require("playwright-core");

const [url, prefix, range, logged, mode] = process.argv.slice(2);
const frames = mode === "frames";
// The recording's first and last step, and the log time of its last row
// (`pd-viewer inspect FILE --range step`, `--range log_time`): the viewer
// has loaded it all when its timelines reach them (the step range is
// whole well before the last rows are in).
const [first, last] = range.split(" ").map(Number);
const lastLogged = Number(logged.split(" ")[1]);
const WIDTH = 1600, HEIGHT = 1000;
// The tabs' titles in the viewer's top bar at 1600 × 1000 (blueprint.rs TABS).
const TABS = [["rollouts", 44], ["denoising", 134], ["latency", 219]];
const LOAD_TIMEOUT_MS = Number(process.env.SCREENSHOT_LOAD_TIMEOUT_MS ?? 300000);
const SETTLE_MS = Number(process.env.SCREENSHOT_SETTLE_MS ?? 3000);
const SETTLE_TIMEOUT_MS = Number(process.env.SCREENSHOT_SETTLE_TIMEOUT_MS ?? 120000);

const browser = await chromium.launch({
  executablePath: "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
});
try {
  const page = await browser.newPage({ viewport: { width: WIDTH, height: HEIGHT } });
  page.on("pageerror", (e) => console.error(`page error: ${e}`));
  await page.route("**/re_viewer.js", async (route) => {
    const response = await route.fetch();
    const hook = ";(function(){const Handle=wasm_bindgen.WebHandle;" +
      "wasm_bindgen.WebHandle=function(o){const h=new Handle(o);window.__pdHandle=h;return h;};})();\n";
    await route.fulfill({ response, body: (await response.text()) + "\n" + hook });
  });
  await page.goto(url);
  const state = () => page.evaluate(() => {
    const h = window.__pdHandle;
    const rec = h && h.get_active_recording_id();
    if (!rec) return null;
    return {
      rec,
      timeline: h.get_active_timeline(rec),
      range: h.get_timeline_time_range(rec, "step") ?? null,
      logged: (h.get_timeline_time_range(rec, "log_time") ?? { max: null }).max,
    };
  });
  // Loaded: the step timeline spans the recording's, and stays so a moment.
  const started = Date.now();
  let s = null, still = 0;
  while (still < 2) {
    if (Date.now() - started > LOAD_TIMEOUT_MS) throw new Error(`the viewer did not load the recording (steps ${first} … ${last}) in ${LOAD_TIMEOUT_MS / 1000} s: ${JSON.stringify(s)}`);
    await page.waitForTimeout(2000);
    s = await state();
    // log_time is in ns, past 2^53: equal to within a millisecond.
    const whole = s && s.range && s.range.min === first && s.range.max === last
      && Math.abs(s.logged - lastLogged) < 1e6;
    still = whole ? still + 1 : 0;
  }
  console.log(`loaded in ${((Date.now() - started) / 1000).toFixed(0)} s: steps ${s.range.min} … ${s.range.max}`);
  if (s.timeline !== "step") throw new Error(`the viewer opened on the ${s.timeline} timeline, not step`);
  const { min, max } = s.range;
  const opened = await page.evaluate((rec) => window.__pdHandle.get_time_for_timeline(rec, "step"), s.rec);
  const setTime = async (t) => {
    for (let tries = 0; tries < 10; tries++) {
      const now = await page.evaluate(([rec, t]) => {
        const h = window.__pdHandle;
        h.set_playing(rec, false);
        h.set_time_for_timeline(rec, "step", t);
        return h.get_time_for_timeline(rec, "step");
      }, [s.rec, t]);
      if (now === t) return;
      await page.waitForTimeout(1000);
    }
    throw new Error(`the viewer's time would not go to step ${t}`);
  };
  // The viewer draws a tab's plots over several frames (a few a second on
  // SwiftShader), and egui draws a frame only when something happens: the
  // pointer is moved over the empty top bar before each shot, and a shot
  // is taken once two in a row, SETTLE_MS apart, are the same picture.
  let wiggle = 0;
  const nudge = async () => {
    wiggle = 1 - wiggle;
    await page.mouse.move(800 + 4 * wiggle, 12);
  };
  const settledShot = async (path) => {
    const began = Date.now();
    await nudge();
    let previous = await page.screenshot();
    for (;;) {
      await page.waitForTimeout(SETTLE_MS);
      await nudge();
      await page.waitForTimeout(500);
      const shot = await page.screenshot();
      if (shot.equals(previous)) break;
      if (Date.now() - began > SETTLE_TIMEOUT_MS) {
        console.error(`${path}: the picture still changed after ${SETTLE_TIMEOUT_MS / 1000} s; saved as it was`);
        break;
      }
      previous = shot;
    }
    await page.screenshot({ path });
    return ((Date.now() - began) / 1000).toFixed(0);
  };
  const steps = {
    rollouts: max >= 1 ? [["first", 1], ["middle", Math.round(max / 2)]] : [],
    denoising: min < 0 ? [["first", min], ["middle", Math.round(min / 2)]] : [],
    latency: [],
  };
  for (const [tab, x] of TABS) {
    await page.mouse.click(x, 40);
    if (frames) {
      for (const [name, t] of steps[tab]) {
        await setTime(t);
        const took = await settledShot(`${prefix}-${tab}-${name}.png`);
        console.log(`${prefix}-${tab}-${name}.png: step ${t} (settled in ${took} s)`);
      }
      await setTime(opened);
    }
    const took = await settledShot(`${prefix}-${tab}.png`);
    console.log(`${prefix}-${tab}.png: step ${opened}, as opened (settled in ${took} s)`);
  }
} finally {
  await browser.close();
}
