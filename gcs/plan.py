"""Missions as ground stations keep them: QGroundControl's ``.plan`` files (JSON), read and written.

A plan's ``mission.items`` are ``SimpleItem``s: ``command`` (MAV_CMD), ``frame`` (MAV_FRAME),
``params`` (seven values: param1..4, then latitude, longitude, altitude; ``null`` = NaN) — older
files give four params and a ``coordinate`` [lat, lon, alt] instead — and ``autoContinue``.
``mission.plannedHomePosition`` is [lat, lon, alt AMSL]: where the planner put home (the vehicle
flies from its own home; the CLI says when they differ).  Anything else in ``mission.items``
(QGC's ComplexItems: surveys, corridor scans) is refused with the item named: the vehicle flies
single items only.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from mavlink_links import mavlink as M

LOCAL_FRAMES = frozenset({M.MAV_FRAME_LOCAL_NED})
"""Frames whose x, y are metres (MISSION_ITEM_INT: × 1e4); the others here are degrees (degE7)."""


class PlanError(ValueError):
    """A .plan file that cannot be flown, with the reason (one line)."""


@dataclass(frozen=True)
class PlanItem:
    """One mission item: x, y in degrees (global frames) or metres (MAV_FRAME_LOCAL_NED), z in m."""

    command: int
    frame: int
    params: tuple[float, float, float, float]
    x: float
    y: float
    z: float
    autocontinue: int = 1

    def wire_xy(self) -> tuple[int, int]:
        """x, y as MISSION_ITEM_INT carries them (degE7, or m × 1e4 in the local frame)."""
        scale = 1e4 if self.frame in LOCAL_FRAMES else 1e7
        return (
            int(round(self.x * scale)) if math.isfinite(self.x) else 0,
            int(round(self.y * scale)) if math.isfinite(self.y) else 0,
        )

    @classmethod
    def from_wire(cls, msg) -> PlanItem:
        """From a MISSION_ITEM_INT the vehicle sent."""
        scale = 1e4 if msg.frame in LOCAL_FRAMES else 1e7
        return cls(
            msg.command,
            msg.frame,
            (msg.param1, msg.param2, msg.param3, msg.param4),
            msg.x / scale,
            msg.y / scale,
            msg.z,
            msg.autocontinue,
        )

    def name(self) -> str:
        e = M.enums["MAV_CMD"]
        return e[self.command].name.replace("MAV_CMD_", "") if self.command in e else f"command {self.command}"


@dataclass(frozen=True)
class Plan:
    items: list[PlanItem]
    planned_home: tuple[float, float, float] | None = None
    """[lat deg, lon deg, alt m AMSL] from the file, if it has one."""


def _num(v, what: str) -> float:
    if v is None:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise PlanError(f"{what}: {v!r} is not a number")
    return float(v)


def parse_plan(doc) -> Plan:
    """A decoded .plan document -> its items (PlanError naming what is wrong)."""
    if not isinstance(doc, dict) or not isinstance(doc.get("mission"), dict):
        raise PlanError('not a QGroundControl plan: no "mission" object')
    mission = doc["mission"]
    raw = mission.get("items")
    if not isinstance(raw, list) or not raw:
        raise PlanError("the plan has no mission items (mission.items is empty or missing)")
    items = []
    for i, it in enumerate(raw):
        where = f"mission item {i}"
        if not isinstance(it, dict):
            raise PlanError(f"{where}: not an object")
        kind = it.get("type", "SimpleItem")
        if kind != "SimpleItem":
            pattern = it.get("complexItemType", kind)
            raise PlanError(f"{where}: {pattern} ({kind}) is not supported, only SimpleItem")
        if "command" not in it:
            raise PlanError(f'{where}: no "command"')
        command = int(_num(it["command"], f"{where} command"))
        frame = int(_num(it.get("frame", M.MAV_FRAME_GLOBAL_RELATIVE_ALT), f"{where} frame"))
        params = it.get("params", [])
        if not isinstance(params, list):
            raise PlanError(f"{where}: params must be a list")
        vals = [_num(v, f"{where} params[{k}]") for k, v in enumerate(params)]
        if len(vals) == 7:
            p, (x, y, z) = vals[:4], vals[4:]
        elif len(vals) == 4 and isinstance(it.get("coordinate"), list) and len(it["coordinate"]) == 3:
            p, (x, y, z) = vals, [_num(v, f"{where} coordinate") for v in it["coordinate"]]
        else:
            raise PlanError(f"{where}: params must hold 7 values (or 4 and a 3-value coordinate), got {len(vals)}")
        auto = it.get("autoContinue", True)
        items.append(PlanItem(command, frame, tuple(p), x, y, z, 1 if auto else 0))
    home = mission.get("plannedHomePosition")
    planned = None
    if home is not None:
        if not (isinstance(home, list) and len(home) == 3):
            raise PlanError("mission.plannedHomePosition must be [lat, lon, alt]")
        planned = tuple(_num(v, "plannedHomePosition") for v in home)
    return Plan(items, planned)


def read_plan(path: str | Path) -> Plan:
    """A .plan file's mission (PlanError: missing, not JSON, or not flyable, with the reason)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise PlanError(f"cannot read {p}: {exc.strerror or exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PlanError(f"{p} is not JSON: {exc.msg} at line {exc.lineno}") from None
    return parse_plan(doc)


def _json_num(v: float):
    return None if not math.isfinite(v) else v


def plan_document(items: list[PlanItem], home: tuple[float, float, float] | None) -> dict:
    """A .plan document QGroundControl opens (firmwareType 12 = PX4, vehicleType 2 = quadrotor)."""
    out = []
    for i, it in enumerate(items):
        out.append(
            {
                "type": "SimpleItem",
                "command": it.command,
                "frame": it.frame,
                "doJumpId": i + 1,
                "autoContinue": bool(it.autocontinue),
                "params": [_json_num(v) for v in (*it.params, it.x, it.y, it.z)],
            }
        )
    mission = {
        "version": 2,
        "firmwareType": 12,
        "vehicleType": 2,
        "cruiseSpeed": 0.5,
        "hoverSpeed": 0.5,
        "items": out,
        "plannedHomePosition": list(home) if home is not None else [0, 0, 0],
    }
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "uav-sac",
        "mission": mission,
        "geoFence": {"version": 2, "circles": [], "polygons": []},
        "rallyPoints": {"version": 2, "points": []},
    }


def write_plan(path: str | Path, items: list[PlanItem], home: tuple[float, float, float] | None) -> None:
    Path(path).write_text(json.dumps(plan_document(items, home), indent=2) + "\n")
