// Open a page (the Rerun web viewer) in Debian's chromium as a person would, let it draw for
// WAIT_S seconds, and screenshot it.  The viewer draws on a canvas (egui): what it shows is in
// the pixels, which the Python side reads (OCR).
// usage: node look.mjs URL SCREENSHOT.png WAIT_S
import { chromium } from "playwright-core";

const [url, shot, waitS] = process.argv.slice(2);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-sandbox", "--disable-gpu",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"],
});
try {
  const page = await browser.newPage({ viewport: { width: 1600, height: 1000 } });
  const t0 = Date.now();
  await page.goto(url, { waitUntil: "load", timeout: 60000 });
  await page.waitForTimeout(Number(waitS) * 1000);
  const shotWall = Date.now();
  await page.screenshot({ path: shot, timeout: 120000 });
  console.log(JSON.stringify({ url, screenshot: shot, seconds: (Date.now() - t0) / 1000, shot_wall_ms: shotWall }));
} finally {
  await browser.close();
}
