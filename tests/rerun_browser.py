"""Looking at the Rerun web viewer as a person does: Debian's chromium driven by playwright-core
(tests/browser/look.mjs) takes a screenshot; tesseract reads it (the viewer draws on a canvas,
so what it shows is only in the pixels).  And what a recording file holds (:func:`rrd_printed`,
:func:`rrd_row_counts`)."""

from __future__ import annotations

import difflib
import json
import os
import re
import shutil
import socket
import subprocess
from pathlib import Path

BROWSER_DIR = Path(__file__).resolve().parent / "browser"


def require_tools() -> None:
    """Skip on a developer's machine without them; fail in CI (scripts/setup.sh --dev installs them)."""
    from tests.test_interop import _require

    tools = {"chromium": shutil.which("chromium"), "node": shutil.which("node"), "tesseract": shutil.which("tesseract"),
             "playwright-core": (BROWSER_DIR / "node_modules" / "playwright-core").exists() or None}
    missing = [k for k, v in tools.items() if v is None]
    _require(not missing, f"browser test tools {missing} (scripts/setup.sh --dev installs them)")


def viewer_url(web_port: int, grpc_port: int) -> str:
    return f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"


def screenshot(url: str, png: Path, wait_s: float, shots: int = 1, every_s: float = 0.0,
               stamp: bool = False, trace: Path | None = None, viewport: tuple[int, int] = (1600, 1000)) -> dict:
    """Open ``url``, let it draw ``wait_s``, take ``shots`` screenshots ``every_s`` apart (``png``,
    or ``png``'s stem + ``_0``, ``_1``, ... for several); returns look.mjs's JSON: per shot in
    ``shots``, ``shot_wall_ms`` / ``shot_end_ms`` (when it was asked for / returned, ms since the
    epoch) and ``frames_ms``, the page's animation frames around it. With ``stamp`` every frame
    also carries its own clock in its pixels (read it with ``frame_stamp_ms``); with ``trace`` a
    Chrome trace of the shots is written there (``presented_wall_ms`` follows a stamped frame to
    the screen).  ``viewport``: the page's size in CSS pixels (device scale 1)."""
    env = dict(os.environ, CHROMIUM=shutil.which("chromium") or "", STAMP="1" if stamp else "0",
               TRACE=str(trace) if trace else "", VIEWPORT=f"{viewport[0]}x{viewport[1]}")
    r = subprocess.run(["node", "look.mjs", url, str(png), str(wait_s), str(shots), str(every_s)], cwd=BROWSER_DIR,
                       capture_output=True, text=True, timeout=wait_s + shots * (every_s + 120) + 120, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def rrd_printed(path: Path) -> str:
    """``rerun rrd print --verbose`` of a recording or blueprint file: what travels in it."""
    from gcs.sources import rerun_executable

    return subprocess.run([rerun_executable(), "rrd", "print", "--verbose", str(path)], capture_output=True,
                          text=True, timeout=120, check=True).stdout


def rrd_row_counts(path: Path) -> dict[str, int]:
    """Rows per entity path of an .rrd file (read back through rerun's chunk reader)."""
    from rerun.chunk import RrdReader

    counts: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream():
        if chunk.is_static:
            counts[chunk.entity_path] = counts.get(chunk.entity_path, 0)
            continue
        counts[chunk.entity_path] = counts.get(chunk.entity_path, 0) + chunk.num_rows
    return counts


def frame_stamp_ms(png: Path, info: dict) -> float | None:
    """The wall clock (ms since the epoch) of the frame a stamped screenshot captured, read off its
    top-right strip (look.mjs): None when the strip is not there or does not check (sync pair or
    parity wrong), so a misread never passes for a time."""
    from PIL import Image

    bits, cell = info["stamp_bits"], info["stamp_cell_px"]
    im = Image.open(png).convert("L")
    x0 = im.width - (bits + 3) * cell
    values = [im.getpixel((x0 + i * cell + cell // 2, cell // 2)) for i in range(bits + 3)]
    if any(40 < v < 215 for v in values):
        return None
    on = [v >= 128 for v in values]
    payload = on[2:2 + bits]
    if not (on[0] and not on[1]) or sum(payload) % 2 != on[-1]:
        return None
    return info["stamp_t0_ms"] + sum(1 << (bits - 1 - i) for i, b in enumerate(payload) if b)


TIME_PANEL_PX = 60
"""The bottom band of the viewer that holds the time panel (its cursor: ``cursor_time_s``)."""


def ocr_lines(png: Path, bottom_px: int | None = None) -> list[str]:
    """Tesseract on the screenshot scaled 3x in grey (UI text is small); non-empty lines.
    ``bottom_px``: read only that band at the bottom (the time panel: ~15x faster)."""
    from PIL import Image

    up = png.with_name(png.stem + "_ocr.png")
    im = Image.open(png).convert("L")
    if bottom_px is not None:
        im = im.crop((0, im.height - bottom_px, im.width, im.height))
    im.resize((im.width * 3, im.height * 3), Image.LANCZOS).save(up)
    # one OpenMP thread: on this 2-core machine tesseract's spinning threads made a read ~9x slower
    r = subprocess.run(["tesseract", str(up), "-", "--psm", "11"], capture_output=True, text=True, timeout=180,
                       env=dict(os.environ, OMP_THREAD_LIMIT="1"))
    up.unlink(missing_ok=True)
    assert r.returncode == 0, r.stderr
    return [ln.strip() for ln in r.stdout.splitlines() if ln.strip()]


def seen(name: str, lines: list[str]) -> bool:
    """``name`` on one OCR line, allowing a misread character or two (a bracket, a 'g' for 'q')."""
    want = name.lower()
    for line in lines:
        line = line.lower()
        if want in line:
            return True
        for i in range(max(1, len(line) - len(want) + 1)):
            if difflib.SequenceMatcher(None, want, line[i:i + len(want)]).ratio() >= 0.85:
                return True
    return False


def cursor_time_s(lines: list[str]) -> float | None:
    """The time panel's cursor ("+51.600s"): the only time the viewer prints with milliseconds
    (always three decimals, so a unit 's' read as '5', "+32.2995", is still that time)."""
    times = [float(m.group(1)) for ln in lines for m in re.finditer(r"\+(\d+\.\d{3})\s?[s5]", ln)]
    return max(times) if times else None


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def read_cursor_s(png: Path) -> float | None:
    """The time cursor of a shot: the time-panel band first (fast), the whole shot when the band
    misreads it (seen: "+47100s", the decimal point lost; the whole shot read 47.1)."""
    shown = cursor_time_s(ocr_lines(png, bottom_px=TIME_PANEL_PX))
    return shown if shown is not None else cursor_time_s(ocr_lines(png))


def presented_wall_ms(trace: Path, stamps_ms: list[int]) -> dict[int, tuple[float, float | None]]:
    """When each stamped frame reached the screen and when the next page frame replaced it (wall
    clock, ms; None: not in the trace), from look.mjs's TRACE: the frame's user-timing mark
    ("stamp <ms>") lies in the main-thread stage of one compositor frame (PipelineReporter's
    SendBeginMainFrameToCommit) and that frame's reporter ends at its presentation; trace time is
    mapped to wall time by the marks themselves.  A stamp whose frame is not found, or was not
    presented, is left out."""
    events = json.loads(trace.read_text())
    events = events["traceEvents"] if isinstance(events, dict) else events
    marks: dict[int, tuple[int, float]] = {}  # stamp -> (pid, trace ms)
    for e in events:
        name = e.get("name", "")
        if name.startswith("stamp ") and e.get("cat") == "blink.user_timing" and e.get("ph") in ("R", "I", "n", "b"):
            marks.setdefault(int(name.split()[1]), (e["pid"], e["ts"] / 1000.0))
    if not marks:
        return {}
    offset = sorted(stamp - ts for stamp, (_, ts) in marks.items())[len(marks) // 2]
    frames, open_ = [], {}
    for e in sorted((e for e in events if e.get("ph") in ("b", "e")), key=lambda e: e["ts"]):
        key = (e["pid"], e.get("id") or str(e.get("id2")))
        if e["name"] == "PipelineReporter":
            if e["ph"] == "b":
                open_[key] = {"pid": e["pid"], "args": e.get("args", {}), "main": [None, None]}
            elif key in open_:
                frame = open_.pop(key)
                frame["end_ms"] = e["ts"] / 1000.0
                frames.append(frame)
        elif e["name"] == "SendBeginMainFrameToCommit" and key in open_:
            open_[key]["main"][0 if e["ph"] == "b" else 1] = e["ts"] / 1000.0
    def presented(f: dict) -> bool:
        state = (f["args"].get("frame_reporter") or f["args"].get("chrome_frame_reporter") or {}).get("state")
        return state == "STATE_PRESENTED_ALL" and None not in f["main"]

    shown = sorted((f for f in frames if presented(f)), key=lambda f: f["end_ms"])
    out = {}
    for stamp in stamps_ms:
        if stamp not in marks:
            continue
        pid, ts = marks[stamp]
        page = [f for f in shown if f["pid"] == pid]
        i = next((i for i, f in enumerate(page) if f["main"][0] <= ts <= f["main"][1]), None)
        if i is None:
            continue
        replaced = page[i + 1]["end_ms"] + offset if i + 1 < len(page) else None
        out[stamp] = (page[i]["end_ms"] + offset, replaced)
    return out
