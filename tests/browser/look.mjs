// Open a page (the Rerun web viewer) in Debian's chromium as a person would, let it draw for
// WAIT_S seconds, and take SHOTS screenshots EVERY_S apart.  The viewer draws on a canvas
// (egui): what it shows is in the pixels, which the Python side reads (OCR).
//
// Rendering: WebGL on ANGLE on Mesa's EGL (llvmpipe, Debian's software rasteriser, which chromium
// already depends on).  Measured here it draws the viewer ~3x faster than ANGLE's SwiftShader
// (1.9-2.3 against 0.66 frames/s at 1600x1000), and a software renderer is all a GPU-less machine
// has.  The page itself is composited in software (--disable-gpu-compositing): compositing it
// with GL on llvmpipe took ~215 ms a frame and queued frames behind each other, 634-770 ms from
// a frame's callback to the screen; Chrome's software compositor takes 212-304 ms (a TRACE of
// the live-view test, 2026-12-16).
//
// The page records the wall clock of every animation frame (per shot: `frames_ms`, and `fps`).
// With STAMP=1 it also draws that clock into every frame it paints, so a shot carries the time
// of its own frame: a strip of STAMP_BITS black/white 8 px cells in the top-right
// corner (a white-black sync pair, then the milliseconds since `stamp_t0_ms`, most significant
// bit first, then an even-parity cell), updated in the same animation frame in which the viewer
// draws its canvas; tests/rerun_browser.py reads it back (`frame_stamp_ms`).
//
// usage: [STAMP=1] [TRACE=FILE] [VIEWPORT=WxH] node look.mjs URL SCREENSHOT.png WAIT_S [SHOTS EVERY_S]
//   SCREENSHOT.png for one shot; SCREENSHOT_0.png, _1, ... for several.
import { chromium } from "playwright-core";

const [url, shot, waitS, shotsArg, everyArg] = process.argv.slice(2);
const shots = Number(shotsArg || 1);
const STAMP_BITS = 24; // ms since stamp_t0_ms: 4.6 h
const STAMP_CELL_PX = 8;
const everyS = Number(everyArg || 0);
const browser = await chromium.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  args: ["--use-angle=gl-egl", "--ignore-gpu-blocklist", "--disable-gpu-compositing", "--no-sandbox",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run"],
});
try {
  const [width, height] = (process.env.VIEWPORT || "1600x1000").split("x").map(Number);
  const page = await browser.newPage({ viewport: { width, height } });
  const t0 = Date.now();
  await page.goto(url, { waitUntil: "load", timeout: 60000 });
  const stamp = process.env.STAMP === "1";
  const stampT0 = Date.now();
  await page.evaluate(([stamp, t0, bits, cell]) => {
    window.__frames = [];
    let cells = [];
    if (stamp) {
      const strip = document.createElement("div");
      strip.style.cssText = `position:fixed;top:0;right:0;z-index:2147483647;display:flex;pointer-events:none`;
      for (let i = 0; i < bits + 3; i++) {
        const c = document.createElement("div");
        c.style.cssText = `width:${cell}px;height:${cell}px;background:#000`;
        strip.appendChild(c);
        cells.push(c);
      }
      document.body.appendChild(strip);
    }
    const paint = (now) => {
      const ms = now - t0;
      let ones = 0;
      cells[0].style.background = "#fff";
      cells[1].style.background = "#000";
      for (let i = 0; i < bits; i++) {
        const bit = Math.floor(ms / 2 ** (bits - 1 - i)) % 2;
        ones += bit;
        cells[2 + i].style.background = bit ? "#fff" : "#000";
      }
      cells[bits + 2].style.background = ones % 2 ? "#fff" : "#000";
    };
    const tick = () => {
      const now = Date.now();
      window.__frames.push(now);
      if (cells.length) {
        paint(now);
        performance.mark(`stamp ${now}`); // ties the stamp to this frame in a TRACE
      }
      requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
  }, [stamp, stampT0, STAMP_BITS, STAMP_CELL_PX]);
  await page.waitForTimeout(Number(waitS) * 1000);
  const out = [];
  // TRACE=FILE: a Chrome trace of the shots: the compositor's per-frame pipeline up to the frame's
  // presentation on screen (PipelineReporter) and, with STAMP=1, a user-timing mark in each
  // frame's callback naming its stamp, so a shot's frame can be followed to the screen
  if (process.env.TRACE) {
    await browser.startTracing(page, { categories: ["benchmark", "cc", "blink.user_timing",
      "disabled-by-default-devtools.timeline.frame"] });
  }
  for (let i = 0; i < shots; i++) {
    if (i > 0) await page.waitForTimeout(everyS * 1000);
    const path = shots === 1 ? shot : shot.replace(/\.png$/, `_${i}.png`);
    const start = Date.now();
    await page.screenshot({ path, timeout: 120000 });
    const end = Date.now();
    const frames = await page.evaluate(() => window.__frames.splice(0));
    const span = frames.length > 1 ? (frames[frames.length - 1] - frames[0]) / 1000 : 0;
    out.push({ screenshot: path, shot_wall_ms: start, shot_end_ms: end,
               frames_ms: frames.filter((t) => t >= start - 2000 && t <= end),
               fps: span > 0 ? (frames.length - 1) / span : null });
  }
  if (process.env.TRACE) {
    await page.waitForTimeout(3000); // the last shot's frame reaches the screen and is replaced
    (await import("node:fs")).writeFileSync(process.env.TRACE, await browser.stopTracing());
  }
  console.log(JSON.stringify({ url, seconds: (Date.now() - t0) / 1000, opened_wall_ms: t0, shots: out,
                               ...(stamp ? { stamp_t0_ms: stampT0, stamp_bits: STAMP_BITS,
                                             stamp_cell_px: STAMP_CELL_PX } : {}) }));
} finally {
  await browser.close();
}
