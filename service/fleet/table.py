"""The fleet's durable material table, in SQLite.

One row per (robot, material): that robot's whole evidence on it (the
layout of :func:`workers.traction.evidence_to_dict`, as JSON text), the
robot's stamp and when the table took it. A newer report from a robot
replaces its rows (an upsert); an older one (stamp going backwards, a
replayed message) is refused, so a late duplicate never undoes news.

Durability: WAL journal with ``synchronous=FULL``: a committed report
survives a crash or ``kill -9`` of the fleet node and a power cut.
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path

from service.fleet.wire import FleetReport
from workers.traction import MaterialEvidence, evidence_from_dict, evidence_to_dict

__all__ = ["FleetTable"]

_SCHEMA = """
CREATE TABLE IF NOT EXISTS evidence (
    robot     TEXT NOT NULL,
    material  TEXT NOT NULL,
    stamp_s   REAL NOT NULL,
    stored_s  REAL NOT NULL,
    evidence  TEXT NOT NULL,
    PRIMARY KEY (robot, material)
);
"""


class FleetTable:
    """The table at ``path`` (created if absent). Not thread-safe: one owner."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(self.path, isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            msg = f"fleet table {self.path}: {exc}"
            raise ValueError(msg) from None
        self.refused_stale = 0

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> FleetTable:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def put(self, report: FleetReport) -> bool:
        """Store a robot's report in one transaction; False if it is older than what is kept."""
        row = self._db.execute(
            "SELECT MAX(stamp_s) FROM evidence WHERE robot = ?", (report.robot,)
        ).fetchone()
        if row[0] is not None and report.stamp_s < row[0]:
            self.refused_stale += 1
            return False
        now = time.time()
        with self._db:  # one transaction: a report lands whole or not at all
            self._db.execute("BEGIN")
            for name, ev in report.materials.items():
                self._db.execute(
                    "INSERT INTO evidence (robot, material, stamp_s, stored_s, evidence) "
                    "VALUES (?, ?, ?, ?, ?) ON CONFLICT (robot, material) DO UPDATE SET "
                    "stamp_s = excluded.stamp_s, stored_s = excluded.stored_s, "
                    "evidence = excluded.evidence",
                    (report.robot, name, report.stamp_s, now, json.dumps(evidence_to_dict(ev))),
                )
        return True

    def reports(self) -> list[FleetReport]:
        """Everything kept, one report per robot."""
        by: dict[str, tuple[float, dict[str, MaterialEvidence]]] = {}
        for robot, name, stamp, text in self._db.execute(
            "SELECT robot, material, stamp_s, evidence FROM evidence ORDER BY robot, material"
        ):
            stamp0, mats = by.setdefault(robot, (stamp, {}))
            mats[name] = evidence_from_dict(json.loads(text), f"fleet table {robot}/{name}")
            by[robot] = (max(stamp0, stamp), mats)
        return [FleetReport(robot=r, stamp_s=s, materials=m) for r, (s, m) in by.items()]

    def counts(self) -> dict[str, int]:
        robots, rows = self._db.execute(
            "SELECT COUNT(DISTINCT robot), COUNT(*) FROM evidence"
        ).fetchone()
        return {"robots": int(robots), "rows": int(rows), "refused_stale": self.refused_stale}
