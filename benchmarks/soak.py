"""Long flights, measured (issue 26 item 5): the whole stack flies a looping mission for hours of
vehicle time while the ground station samples what would betray a leak or a drift.

The stack, as processes on loopback (ports free, or given: one in use is an error): the firmware,
the JSBSim simulator in lockstep at ``--speed-factor``, the companion flying the default policy,
the recorder (``uav view --save soak.rrd --tlog-out soak.tlog --ulog soak.ulg``, with ``--view
web`` also the Rerun web viewer it serves) and this process as the ground station
(:class:`gcs.client.VehicleClient`).  The ground station arms, takes off, uploads a square of
waypoints and starts it in AUTO.MISSION; each time the mission ends (holding at its last
waypoint, AUTO.LOITER) it starts it again (MAV_CMD_MISSION_START from the end begins at item 0).

Every ``sample_every_s`` of wall clock (and at the start and the end) a sample: the RSS of each
process, the recording files' sizes, the vehicle's clock against the wall's (the lockstep's speed),
the messages the ground station read (heartbeats and positions per vehicle and per wall second,
MAVLink sequence gaps), the tracking error (position against the target in force, moved on by
its velocity to the position's time, as the vehicle extrapolates it) and the distance to the
waypoint in force.  The samples go to ``soak.csv`` beside the recordings as they are taken; the
result is one JSON line (the benchmarks' convention): RSS per process at the start, after the
warm-up (vehicle hour 1 when the run covers two or more, else the first sample ``warmup_s`` of
wall clock in) and at the end, the growth between those two and a fitted slope per vehicle hour,
file sizes per vehicle hour, rates, and the final error (holding at the last waypoint after the
last loop).

Everything started is stopped on the way out, also on an error, Ctrl-C or SIGTERM: the vehicle
first, then the recorder (which drains what the vehicle sent, then writes the .ulg).
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gcs.client import GcsError, VehicleClient
from gcs.plan import PlanItem
from mavlink_links import FIRMWARE_COMPID, VEHICLE_SYSID, free_udp_port, mavlink
from mavlink_links.launch import UAV, ProcessGroup, udp_port_bound

SQUARE_SIDE_M = 1.0
ALTITUDE_M = 1.7
SAMPLE_EVERY_S = 60.0
WARMUP_WALL_S = 120.0
"""Short runs: the growth is measured from the first sample this long (wall) into the flight,
past the imports, the JIT-free but cache-filling first minutes and the socket buffers' filling."""
WARMUP_VEHICLE_S = 3600.0
"""Runs of two vehicle hours or more: the growth is measured from vehicle hour 1."""
RECORDER_CATCH_UP_S = 600.0
"""At the end the recorder may be behind the vehicle (it reads the whole flight's telemetry, and
logs each message to Rerun): once the vehicle has stopped, the recorder is given this long to
read what waits in its socket before it is stopped (a stopped ``uav view`` reads no more)."""
RECORDER_STOP_S = 600.0
"""The recorder's stop: it converts the whole tlog to a .ulg (minutes for a long flight); past
this it is killed."""
FINAL_HOLD_S = 5.0
"""Vehicle seconds held at the last waypoint before the final error is read."""
POSITION_HZ = 10.0
"""LOCAL_POSITION_NED's rate (the firmware's TEL_RATE_POS default): what the positions seen are
compared with."""
PROCESSES = ("firmware", "simulator", "companion", "recorder", "gcs")
"""Every process sampled ('gcs': this one, the ground station); with --view web also 'web-viewer'."""
VIEWS = ("record", "web", "none")


class SoakError(RuntimeError):
    """The flight stopped being the flight under test (a process died, the mission was interrupted)."""


def square_mission(side_m: float = SQUARE_SIDE_M, altitude_m: float = ALTITUDE_M) -> list[PlanItem]:
    """A square of waypoints (local NED), from the take-off point back to it."""
    corners = [(side_m, 0.0), (side_m, side_m), (0.0, side_m), (0.0, 0.0)]
    return [PlanItem(mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_FRAME_LOCAL_NED, (0.0, 0.0, 0.0, math.nan),
                     n, e, -altitude_m) for n, e in corners]


def rss_mb(pid: int) -> float | None:
    """Resident memory of ``pid`` in MiB (psutil when installed, else /proc); None once it is gone."""
    try:
        import psutil
    except ImportError:
        psutil = None
    if psutil is not None:
        try:
            return psutil.Process(pid).memory_info().rss / 2**20
        except psutil.Error:
            return None
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def children(pid: int) -> list[int]:
    """Direct children of ``pid`` (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as fh:
            return [int(p) for p in fh.read().split()]
    except OSError:
        return []


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (children, theirs, ...)."""
    out, todo = [], children(pid)
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children(p))
    return out


def check_ports_free(udp: list[int], tcp: list[int]) -> None:
    """A port in use is an error, before anything starts (never a shared port)."""
    for kind, ports in ((socket.SOCK_DGRAM, udp), (socket.SOCK_STREAM, tcp)):
        for port in ports:
            with socket.socket(socket.AF_INET, kind) as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    proto = "UDP" if kind == socket.SOCK_DGRAM else "TCP"
                    raise RuntimeError(f"{proto} port {port} is in use (another vehicle running?)") from None


def udp_socket_queue(port: int) -> tuple[int, int] | None:
    """(bytes waiting, datagrams dropped) of the loopback socket bound to UDP ``port`` (Linux
    /proc/net/udp): a reader that falls behind shows as a backlog, one that fell too far (its
    receive buffer full) as drops.  None if nothing has it bound."""
    try:
        with open("/proc/net/udp") as fh:
            next(fh)
            for line in fh:
                f = line.split()
                if int(f[1].rsplit(":", 1)[1], 16) == port:
                    return int(f[4].split(":")[1], 16), int(f[-1])
    except (OSError, ValueError, IndexError, StopIteration):
        return None
    return None


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Counters:
    """What the ground station has read since the start (the samples difference them)."""

    messages: int = 0
    heartbeats: int = 0
    positions: int = 0
    loops: int = 0
    reached: int = 0
    errors: list[float] = field(default_factory=list)
    """Tracking errors since the last sample (emptied by each one: bounded by the interval)."""


class SoakClient(VehicleClient):
    """The ground station: a :class:`VehicleClient` that counts what it reads and measures the
    tracking error on every position, whoever is waiting on the link."""

    def __init__(self, port: int, waypoints: list[PlanItem], timeout_s: float = 30.0):
        self.count = Counters()
        self.loop_done = False
        self.waypoints = np.array([[w.x, w.y, w.z] for w in waypoints])
        super().__init__(port, timeout_s=timeout_s)
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)

    def _take(self, m) -> None:
        super()._take(m)
        t = m.get_type()
        if t == "BAD_DATA" or m.get_srcSystem() != VEHICLE_SYSID:
            return
        n = self.count
        n.messages += 1
        if t == "HEARTBEAT" and m.get_srcComponent() == FIRMWARE_COMPID:
            n.heartbeats += 1
        elif t == "LOCAL_POSITION_NED":
            n.positions += 1
            tgt = self.latest("POSITION_TARGET_LOCAL_NED")
            if tgt is not None and self.mode() == "AUTO.MISSION":
                lag = (m.time_boot_ms - tgt.time_boot_ms) / 1000.0
                if 0.0 <= lag <= 1.0:
                    at = np.array([tgt.x + tgt.vx * lag, tgt.y + tgt.vy * lag, tgt.z + tgt.vz * lag])
                    n.errors.append(float(np.linalg.norm(np.array([m.x, m.y, m.z]) - at)))
        elif t == "MISSION_ITEM_REACHED":
            n.reached += 1
            if m.seq == len(self.waypoints) - 1:
                n.loops += 1
                self.loop_done = True

    def waypoint_distance(self) -> float:
        cur = self.latest("MISSION_CURRENT")
        seq = min(cur.seq, len(self.waypoints) - 1) if cur is not None else 0
        return float(np.linalg.norm(self.position() - self.waypoints[seq]))

    def link_loss_pct(self) -> float:
        """Frames missing from the vehicle's sequence numbers (pymavlink's count), % of those sent."""
        lost, got = getattr(self.conn, "mav_loss", 0), getattr(self.conn, "mav_count", 0)
        return 100.0 * lost / (lost + got) if lost + got else 0.0


@dataclass
class Soak:
    """One soak run: its configuration, processes and samples."""

    out: Path
    vehicle_s: float | None = None
    wall_s: float | None = None
    speed_factor: str = "max"
    sample_every_s: float = SAMPLE_EVERY_S
    warmup_s: float = WARMUP_WALL_S
    view: str = "record"
    memory_limit: str = "1GiB"
    policy: str = "default"
    ports: dict[str, int] = field(default_factory=dict)
    echo: object = None
    samples: list[dict] = field(default_factory=list)
    pids: dict[str, int] = field(default_factory=dict)
    udp: dict[str, int] = field(default_factory=dict)
    recorder_catch_up: dict = field(default_factory=dict)
    """At the stop: the recorder's backlog when the vehicle stopped, how long it took to read it,
    and the datagrams its socket dropped over the flight (its buffer full: it fell too far behind)."""

    def __post_init__(self) -> None:
        if self.vehicle_s is None and self.wall_s is None:
            raise ValueError("give a vehicle-time or a wall-clock duration")
        for what, v in (("vehicle duration", self.vehicle_s), ("wall duration", self.wall_s)):
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ValueError(f"the {what} must be > 0 s, got {v}")
        if not (self.sample_every_s > 0):
            raise ValueError(f"the sample interval must be > 0 s, got {self.sample_every_s}")
        if self.view not in VIEWS:
            raise ValueError(f"view must be one of {VIEWS}, got {self.view!r}")
        self.out = Path(self.out)
        self.names = [n for n in PROCESSES if n != "recorder" or self.view != "none"]
        if self.view == "web":
            self.names.insert(self.names.index("recorder") + 1, "web-viewer")
        self.files = {} if self.view == "none" else {k: self.out / f"soak.{k}" for k in ("tlog", "rrd", "ulg")}
        self.csv_path = self.out / "soak.csv"
        self.say = self.echo or (lambda text: print(text, file=sys.stderr, flush=True))

    # ------------------------------------------------------------------ processes
    def start(self, group: ProcessGroup) -> SoakClient:
        p = self.udp = {k: self.ports.get(k) or free_udp_port() for k in ("hil", "gcs", "view", "api")}
        web = {k: self.ports.get(k) or free_tcp_port() for k in ("web", "grpc")} if self.view == "web" else {}
        check_ports_free([p[k] for k in ("hil", "gcs", "api")] + ([p["view"]] if self.view != "none" else []),
                         list(web.values()))
        self.out.mkdir(parents=True, exist_ok=True)
        for f in self.files.values():
            f.unlink(missing_ok=True)
        group.start("companion", UAV + ["companion", "--policy", self.policy, "--port", str(p["api"]),
                                        "--report-every", "0"])
        group.wait_ready(lambda: "listening" in group.log("companion"), 60, "the companion listening")
        if self.view != "none":
            cmd = UAV + ["view", "--port", str(p["view"]), "--save", str(self.files["rrd"]),
                         "--tlog-out", str(self.files["tlog"]), "--ulog", str(self.files["ulg"]),
                         "--memory-limit", self.memory_limit]
            if web:
                cmd += ["--web", "--web-port", str(web["web"]), "--grpc-port", str(web["grpc"])]
            group.start("recorder", cmd)
            group.wait_ready(lambda: udp_port_bound(p["view"]), 60, "the recorder listening")
        fw = UAV + ["firmware", "--hil-port", str(p["hil"]), "--lockstep", "--gcs-port", str(p["gcs"]),
                    "--api-port", str(p["api"])]
        if self.view != "none":
            fw += ["--gcs-port", str(p["view"])]
        group.start("firmware", fw)
        group.wait_ready(lambda: udp_port_bound(p["hil"]), 30, "the firmware's HIL port bound")
        group.start("simulator", UAV + ["simulator", "--firmware-port", str(p["hil"]), "--lockstep",
                                        "--speed-factor", self.speed_factor])
        for name, proc in group.procs.items():
            self.pids[name] = proc.pid
        self.pids["gcs"] = os.getpid()
        if self.view == "web":
            group.wait_ready(lambda: "Rerun web viewer" in group.log("recorder"), 60, "the web viewer serving")
            viewers = children(self.pids["recorder"])
            if not viewers:
                raise SoakError("the recorder started no web viewer")
            self.pids["web-viewer"] = viewers[0]
        self.say(f"soak: stack up ({', '.join(f'{k} {v}' for k, v in self.pids.items())}), logs in {self.out}")
        return SoakClient(p["gcs"], square_mission())

    # ------------------------------------------------------------------ samples
    def sample(self, c: SoakClient, t0_wall: float, t0_vehicle_ms: int) -> dict:
        now = time.monotonic()
        vehicle_s = (c.sim_time_ms() - t0_vehicle_ms) / 1000.0
        row: dict = {"wall_s": round(now - t0_wall, 3), "vehicle_s": round(vehicle_s, 3)}
        prev = self.samples[-1] if self.samples else None
        d_wall = row["wall_s"] - prev["wall_s"] if prev else 0.0
        d_vehicle = vehicle_s - prev["vehicle_s"] if prev else 0.0
        row["speed_x"] = round(d_vehicle / d_wall, 2) if d_wall > 0 else None
        for name in self.names:
            pid = self.pids[name]
            # the web viewer is a launcher (the venv's `rerun` entry point) and the server below it
            tree = [pid] + (descendants(pid) if name == "web-viewer" else [])
            mbs = [m for m in map(rss_mb, tree) if m is not None]
            row[f"rss_mb_{name}"] = round(sum(mbs), 2) if mbs else None
        for kind, path in self.files.items():
            row[f"{kind}_mb"] = round(path.stat().st_size / 2**20, 3) if path.exists() else 0.0
        n = c.count
        row.update(messages=n.messages, heartbeats=n.heartbeats, positions=n.positions, loops=n.loops,
                   reached=n.reached)

        def rate(key: str, per: float) -> float | None:
            return round((row[key] - prev[key]) / per, 3) if prev and per > 0 else None

        row["heartbeat_hz_vehicle"] = rate("heartbeats", d_vehicle)
        row["heartbeat_hz_wall"] = rate("heartbeats", d_wall)
        row["position_hz_vehicle"] = rate("positions", d_vehicle)
        row["messages_per_s_wall"] = rate("messages", d_wall)
        row["link_loss_pct"] = round(c.link_loss_pct(), 4)
        for who, port in (("gcs", self.udp["gcs"]), ("recorder", self.udp["view"] if self.view != "none" else None)):
            q = udp_socket_queue(port) if port else None
            row[f"{who}_backlog_kb"] = None if q is None else round(q[0] / 1024, 1)
            row[f"{who}_drops"] = None if q is None else q[1]
        errs = n.errors
        row["tracking_error_mean_m"] = round(float(np.mean(errs)), 4) if errs else None
        row["tracking_error_max_m"] = round(float(np.max(errs)), 4) if errs else None
        row["tracking_samples"] = len(errs)
        n.errors = []
        row["waypoint_distance_m"] = round(c.waypoint_distance(), 4)
        row["mode"] = c.mode()
        self.samples.append(row)
        new = not self.csv_path.exists() or len(self.samples) == 1
        with self.csv_path.open("w" if new else "a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(row))
            if new:
                w.writeheader()
            w.writerow(row)
        rss = ", ".join(f"{k} {row[f'rss_mb_{k}']}" for k in self.names)
        self.say(f"soak: wall {row['wall_s']:.0f} s, vehicle {vehicle_s / 3600:.3f} h "
                 f"({row['speed_x'] or 0:.0f}x), loops {n.loops}, RSS MiB: {rss}")
        return row

    # ------------------------------------------------------------------ flight
    def fly(self, c: SoakClient, group: ProcessGroup) -> dict:
        mission = square_mission()
        c.arm()
        c.takeoff(ALTITUDE_M)
        c.upload_mission(mission)
        c.command(mavlink.MAV_CMD_MISSION_START, 0, len(mission) - 1)
        c.wait(lambda: c.mode() == "AUTO.MISSION", 10.0, "AUTO.MISSION after MISSION_START")
        t0_wall, t0_vehicle_ms = time.monotonic(), c.sim_time_ms()
        self.sample(c, t0_wall, t0_vehicle_ms)
        next_sample = t0_wall + self.sample_every_s
        left_mission = None
        while True:
            c.pump(0.05)
            self._check(c, group)
            vehicle_s = (c.sim_time_ms() - t0_vehicle_ms) / 1000.0
            wall_s = time.monotonic() - t0_wall
            done = ((self.vehicle_s is not None and vehicle_s >= self.vehicle_s)
                    or (self.wall_s is not None and wall_s >= self.wall_s))
            if done:
                break
            mode = c.mode()
            if c.loop_done and mode == "AUTO.LOITER":  # the mission ended, holding: again from item 0
                c.loop_done = False
                c.command(mavlink.MAV_CMD_MISSION_START, 0, len(mission) - 1)
            if mode != "AUTO.MISSION" and not c.loop_done:
                left_mission = left_mission or time.monotonic()
                if time.monotonic() - left_mission > 10.0:
                    raise SoakError(f"mission interrupted: mode {mode} ({'; '.join(c.snap.statustexts[-3:])})")
            else:
                left_mission = None
            if time.monotonic() >= next_sample:
                self.sample(c, t0_wall, t0_vehicle_ms)
                next_sample += self.sample_every_s
            if len(c.snap.statustexts) > 1000:  # a few per loop: keep the recent ones (no call holds an index)
                del c.snap.statustexts[:-100]
        self.sample(c, t0_wall, t0_vehicle_ms)  # the end, with every process still running
        return self._final_error(c, mission)

    def _check(self, c: SoakClient, group: ProcessGroup) -> None:
        dead = group.dead()
        if dead:
            name, rc = dead[0]
            raise SoakError(f"the {name} exited with code {rc}: {group.last_error(name)}")
        if not c.armed():
            raise SoakError(f"the vehicle disarmed: {'; '.join(c.snap.statustexts[-3:])}")

    def _final_error(self, c: SoakClient, mission: list[PlanItem]) -> dict:
        """Let the loop in flight end, hold at its last waypoint, read the distance to it."""
        deadline = time.monotonic() + 120.0
        while not (c.loop_done and c.mode() == "AUTO.LOITER"):
            c.pump(0.05)
            if time.monotonic() > deadline:
                raise SoakError("the last loop did not end within 120 s")
        t_end = c.sim_time_ms() + FINAL_HOLD_S * 1000
        c.wait(lambda: c.sim_time_ms() >= t_end, 60.0, f"{FINAL_HOLD_S} s of vehicle time holding")
        last = np.array([mission[-1].x, mission[-1].y, mission[-1].z])
        tgt = c.target_in_force()
        return {"final_error_m": round(float(np.linalg.norm(c.position() - last)), 4),
                "final_target_error_m": None if tgt is None else round(float(np.linalg.norm(c.position() - tgt)), 4),
                "final_mode": c.mode()}

    def stop(self, group: ProcessGroup) -> None:
        """The vehicle first, then the recorder once it has read what the vehicle sent (its
        socket empty), so the recordings hold the whole flight."""
        for name in ("simulator", "firmware", "companion"):
            group.kill(name, signal.SIGTERM)
        if "recorder" in group.procs:
            t0 = time.monotonic()
            deadline = t0 + RECORDER_CATCH_UP_S
            backlog = udp_socket_queue(self.udp["view"])
            while group.alive("recorder") and time.monotonic() < deadline:
                q = udp_socket_queue(self.udp["view"])
                if q is None or q[0] == 0:
                    break
                time.sleep(0.2)
            end = udp_socket_queue(self.udp["view"]) or backlog
            self.recorder_catch_up = {"backlog_kb_at_stop": None if backlog is None else round(backlog[0] / 1024, 1),
                                      "catch_up_s": round(time.monotonic() - t0, 1),
                                      "drops": None if end is None else end[1]}
            time.sleep(0.5)  # the last datagram read is logged and written
            group.kill("recorder", signal.SIGTERM, timeout_s=RECORDER_STOP_S)
        group.stop()

    # ------------------------------------------------------------------ result
    def result(self) -> dict:
        s = self.samples
        if not s:
            return {}
        first, last = s[0], s[-1]
        hours = last["vehicle_s"] / 3600.0
        w = warmup_index(s, self.warmup_s)
        warm = s[w[0]]
        rss = {}
        for name in self.names:
            key = f"rss_mb_{name}"
            vals = [r[key] for r in s if r[key] is not None]
            start, after, end = first[key], warm[key], last[key]
            tail = [(r["vehicle_s"] / 3600.0, r[key]) for r in s[w[0]:] if r[key] is not None]
            slope = None
            if len(tail) >= 3 and tail[-1][0] > tail[0][0]:
                slope = round(float(np.polyfit([t for t, _ in tail], [v for _, v in tail], 1)[0]), 3)
            rss[name] = {"start": start, "warmup": after, "end": end, "max": max(vals) if vals else None,
                         "growth_pct": None if not (after and end) else round(100.0 * (end - after) / after, 2),
                         "slope_mb_per_vehicle_hour": slope}
        files = {}
        for kind, path in self.files.items():
            size = path.stat().st_size if path.exists() else 0
            files[kind] = {"mb": round(size / 2**20, 3),
                           "mb_per_vehicle_hour": round(size / 2**20 / hours, 3) if hours > 0 else None}
        d_wall, d_vehicle = last["wall_s"] - first["wall_s"], last["vehicle_s"] - first["vehicle_s"]
        speeds = [r["speed_x"] for r in s[1:] if r["speed_x"] is not None]
        errs = [r["tracking_error_mean_m"] for r in s if r["tracking_error_mean_m"] is not None]
        maxes = [r["tracking_error_max_m"] for r in s if r["tracking_error_max_m"] is not None]

        def per(key: str, span: float) -> float | None:
            return round((last[key] - first[key]) / span, 3) if span > 0 else None

        return {
            "wall_s": round(d_wall, 1), "vehicle_s": round(d_vehicle, 1), "vehicle_hours": round(hours, 3),
            "speed_x": round(d_vehicle / d_wall, 2) if d_wall > 0 else None,
            "speed_x_min": min(speeds) if speeds else None, "speed_x_max": max(speeds) if speeds else None,
            "samples": len(s), "warmup": {"rule": w[1], "wall_s": warm["wall_s"], "vehicle_s": warm["vehicle_s"]},
            "rss_mb": rss, "files": files,
            "rates": {"heartbeat_hz_vehicle": per("heartbeats", d_vehicle),
                      "heartbeat_hz_wall": per("heartbeats", d_wall),
                      "position_hz_vehicle": per("positions", d_vehicle),
                      "position_share_pct": round(100 * per("positions", d_vehicle) / POSITION_HZ, 2)
                      if d_vehicle > 0 else None,
                      "messages_per_s_wall": per("messages", d_wall), "link_loss_pct": last["link_loss_pct"]},
            "loops": last["loops"], "items_reached": last["reached"],
            "tracking_error_m": {"mean": round(float(np.mean(errs)), 4) if errs else None,
                                 "max": max(maxes) if maxes else None},
        }

    def run(self) -> dict:
        """Fly, sample, stop; the result (``end``: done, interrupted or error, with the reason)."""
        group = ProcessGroup(log_dir=self.out)
        out: dict = {"benchmark": "soak", "end": "done", "error": None}
        previous = signal.signal(signal.SIGTERM, _interrupt)
        t0 = time.monotonic()
        try:
            c = self.start(group)
            out.update(self.fly(c, group))
            c.close()
        except KeyboardInterrupt:
            out["end"] = "interrupted"
        except (SoakError, GcsError, RuntimeError, TimeoutError) as exc:
            out.update(end="error", error=str(exc))
        finally:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the stop itself is not interrupted
            try:
                self.stop(group)
            finally:
                signal.signal(signal.SIGTERM, previous)
        out.update(self.result())
        out["recorder"] = recorder_summary(group.log("recorder")) if self.view != "none" else None
        if out["recorder"] is not None:
            backlogs = [r["recorder_backlog_kb"] for r in self.samples if r.get("recorder_backlog_kb") is not None]
            out["recorder"].update(self.recorder_catch_up, backlog_kb_max=max(backlogs) if backlogs else None)
        if out["recorder"] and out.get("vehicle_s"):
            pos = out["recorder"].get("positions")
            expected = (self.samples[-1]["vehicle_s"] + FINAL_HOLD_S) * POSITION_HZ
            out["recorder"]["position_share_pct"] = None if pos is None else round(100 * pos / expected, 2)
        out.update(config={"speed_factor": self.speed_factor, "sample_every_s": self.sample_every_s,
                           "warmup_s": self.warmup_s, "view": self.view, "memory_limit": self.memory_limit,
                           "policy": self.policy, "square_side_m": SQUARE_SIDE_M, "altitude_m": ALTITUDE_M,
                           "vehicle_s_asked": self.vehicle_s, "wall_s_asked": self.wall_s},
                   processes=self.names, pids=self.pids, total_wall_s=round(time.monotonic() - t0, 1),
                   csv=str(self.csv_path), out=str(self.out),
                   recordings={k: str(v) for k, v in self.files.items()})
        return out


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def warmup_index(samples: list[dict], warmup_wall_s: float) -> tuple[int, str]:
    """The sample the growth is measured from: vehicle hour 1 when the run covers two vehicle
    hours or more, else the first ``warmup_wall_s`` (wall) into the run, else the one after the
    start; never the last sample (there would be nothing after it)."""
    last = len(samples) - 1
    if samples[-1]["vehicle_s"] >= 2 * WARMUP_VEHICLE_S:
        for i, r in enumerate(samples[:last]):
            if r["vehicle_s"] >= WARMUP_VEHICLE_S:
                return i, "vehicle hour 1"
    for i, r in enumerate(samples[:last]):
        if r["wall_s"] >= warmup_wall_s:
            return i, f"{warmup_wall_s:g} s of wall clock in"
    return min(1, last), "the sample after the start (a run shorter than the warm-up)"


def recorder_summary(log: str) -> dict:
    """What ``uav view`` said it recorded: positions, and the .ulg's topics."""
    out: dict = {"positions": None}
    for line in log.splitlines():
        if line.startswith("recorded ") and " positions" in line:
            out["positions"] = int(line.split()[1])
        elif " -> " in line and line.split(" -> ")[-1].split(":")[0].endswith(".ulg"):
            out["ulog"] = line.split(": ", 1)[-1]
    return out


def run(vehicle_hours: float | None = None, wall_minutes: float | None = None, **kwargs) -> dict:
    """A soak run for ``vehicle_hours`` of vehicle time or ``wall_minutes`` of wall clock
    (whichever comes first when both are given); ``kwargs``: :class:`Soak`'s fields."""
    soak = Soak(vehicle_s=None if vehicle_hours is None else vehicle_hours * 3600.0,
                wall_s=None if wall_minutes is None else wall_minutes * 60.0, **kwargs)
    return soak.run()


def main() -> None:
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicle-hours", type=float, default=None)
    ap.add_argument("--wall-minutes", type=float, default=None)
    ap.add_argument("--speed-factor", default="max")
    ap.add_argument("--sample-every", type=float, default=SAMPLE_EVERY_S)
    ap.add_argument("--warmup", type=float, default=WARMUP_WALL_S)
    ap.add_argument("--view", choices=VIEWS, default="record")
    ap.add_argument("--out", type=Path, default=Path("soak_out"))
    a = ap.parse_args()
    if a.vehicle_hours is None and a.wall_minutes is None:
        ap.error("give --vehicle-hours and/or --wall-minutes")
    result = run(a.vehicle_hours, a.wall_minutes, out=a.out, speed_factor=a.speed_factor,
                 sample_every_s=a.sample_every, warmup_s=a.warmup, view=a.view)
    print(json.dumps(result))
    sys.exit(0 if result["end"] == "done" else 1)


if __name__ == "__main__":
    main()
