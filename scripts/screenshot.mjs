// Opens the web viewer at argv[2] in headless Chromium and saves a
// screenshot of its first tab to argv[3] once the viewer's wasm has loaded
// and drawn the data; with argv[4], also one of the Denoising tab on the
// denoise_step timeline.
import { createRequire } from "node:module";
const require = createRequire(import.meta.url);
const { chromium } = require("playwright-core");

const [url, out, denoisingOut] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: "/usr/bin/chromium",
  args: ["--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
});
const page = await browser.newPage({ viewport: { width: 1600, height: 1000 } });
await page.goto(url);
// The viewer starts its wasm, connects to the proxy and streams the file:
// about 20 s on SwiftShader here. Wait for the canvas, then for the data.
await page.waitForSelector("canvas", { timeout: 120000 });
const settle = Number(process.env.SCREENSHOT_WAIT_MS ?? 60000);
await page.waitForTimeout(settle);
await page.screenshot({ path: out });
if (denoisingOut) {
  // The viewer draws its UI on the canvas (egui): click by position.
  const click = async (x, y) => { await page.mouse.click(x, y); await page.waitForTimeout(3000); };
  // The Denoising tab, the timeline menu, its denoise_step entry (at 1600 × 1000).
  const clicks = (process.env.SCREENSHOT_CLICKS ?? "133,40,130,865,167,892").split(",").map(Number);
  for (let i = 0; i < clicks.length; i += 2) await click(clicks[i], clicks[i + 1]);
  await page.waitForTimeout(5000);
  await page.screenshot({ path: denoisingOut });
}
await browser.close();
