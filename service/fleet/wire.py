"""A robot's fleet report: its slip evidence per material, as one JSON document.

Layout (``format`` 1)::

    {"format": 1, "robot": "carter1", "stamp_s": 12.5,
     "materials": {"snow": <workers.traction.evidence_to_dict>, ...}}

The same per-material layout is what the friction cache file and the fleet
table store, so a report, a row and a file entry are one thing. A report
carries the robot's *whole* evidence: a receiver replaces what it had from
that robot, so a report received twice, or echoed back, counts once.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

from workers.traction import MaterialEvidence, evidence_from_dict, evidence_to_dict

__all__ = [
    "FLEET_FORMAT",
    "FleetReport",
    "decode_report",
    "decode_table",
    "encode_report",
    "encode_table",
]

FLEET_FORMAT = 1


@dataclass(frozen=True, slots=True)
class FleetReport:
    """One robot's evidence. stamp_s: the robot's clock when it was sent, s."""

    robot: str
    stamp_s: float
    materials: dict[str, MaterialEvidence]


def encode_report(report: FleetReport) -> bytes:
    doc = {
        "format": FLEET_FORMAT,
        "robot": report.robot,
        "stamp_s": report.stamp_s,
        "materials": {n: evidence_to_dict(ev) for n, ev in report.materials.items()},
    }
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode("utf-8")


def decode_report(payload: bytes) -> FleetReport:
    """The report in ``payload``; ``ValueError`` naming what is wrong (a newer format too)."""
    try:
        doc = json.loads(payload)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        msg = f"fleet report is not JSON: {exc}"
        raise ValueError(msg) from None
    if not isinstance(doc, dict):
        msg = "fleet report must be a JSON object"
        raise ValueError(msg)
    fmt = doc.get("format")
    if fmt != FLEET_FORMAT:
        msg = f"fleet report format {fmt!r} is not supported (this build reads {FLEET_FORMAT})"
        raise ValueError(msg)
    robot = doc.get("robot")
    if not isinstance(robot, str) or not robot or any(c in robot for c in "/*$#? "):
        msg = f"fleet report: 'robot' must be one key chunk, got {robot!r}"
        raise ValueError(msg)
    stamp = doc.get("stamp_s")
    if isinstance(stamp, bool) or not isinstance(stamp, int | float) or not math.isfinite(stamp):
        msg = f"fleet report: 'stamp_s' must be a finite number, got {stamp!r}"
        raise ValueError(msg)
    mats = doc.get("materials")
    if not isinstance(mats, dict):
        msg = "fleet report: 'materials' must be an object"
        raise ValueError(msg)
    out = {}
    for name, ev in mats.items():
        if not name.strip():
            msg = "fleet report: a material name is empty"
            raise ValueError(msg)
        out[name] = evidence_from_dict(ev, f"fleet report materials[{name!r}]")
    return FleetReport(robot=robot, stamp_s=float(stamp), materials=out)


def encode_table(reports: list[FleetReport]) -> bytes:
    """The fleet table's answer: every robot's report, one JSON document."""
    docs = [json.loads(encode_report(r)) for r in reports]
    return json.dumps({"format": FLEET_FORMAT, "reports": docs}, separators=(",", ":")).encode()


def decode_table(payload: bytes) -> list[FleetReport]:
    """Inverse of :func:`encode_table`; ``ValueError`` naming what is wrong."""
    try:
        doc = json.loads(payload)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        msg = f"fleet table reply is not JSON: {exc}"
        raise ValueError(msg) from None
    if not isinstance(doc, dict) or doc.get("format") != FLEET_FORMAT:
        msg = f"fleet table reply: format must be {FLEET_FORMAT}"
        raise ValueError(msg)
    reports = doc.get("reports")
    if not isinstance(reports, list):
        msg = "fleet table reply: 'reports' must be a list"
        raise ValueError(msg)
    return [decode_report(json.dumps(r).encode()) for r in reports]
