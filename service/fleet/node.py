"""``travmap fleet``'s node: robots' reports in, the durable table out.

It subscribes to every robot's ``<prefix>/fleet/evidence/<robot>`` and
stores each report in the :class:`~service.fleet.table.FleetTable` (a robot
may write only its own key: the secure router's ACL, deploy/zenoh). A robot
that joins asks ``<prefix>/fleet/table`` once and gets every robot's
evidence, including robots that are offline now. A bad report is counted
and logged once per robot, never stored; the node keeps running.
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter

from service.fleet.table import FleetTable
from service.fleet.wire import decode_report, encode_table
from service.runtime.bus import Bus, Query, Subscription
from service.runtime.keys import Keys

__all__ = ["FleetNode"]

log = logging.getLogger(__name__)


class FleetNode:
    """Keeps the fleet's table from the reports on the bus."""

    def __init__(self, bus: Bus, keys: Keys, table: FleetTable) -> None:
        self.bus = bus
        self.keys = keys
        self.table = table
        self.stats: Counter[str] = Counter()
        self._warned: set[str] = set()
        self._sub: Subscription | None = None

    def handle(self, key: str, payload: bytes) -> bool:
        """One report from the bus; True when it was stored."""
        robot = key.rsplit("/", 1)[-1]
        try:
            report = decode_report(payload)
        except ValueError as exc:
            self.stats["bad_reports"] += 1
            if robot not in self._warned:
                self._warned.add(robot)
                log.warning("fleet: bad report on %s (%s); counted, not stored", key, exc)
            return False
        if report.robot != robot:
            # A report must come on its robot's own key (the ACL's unit of trust).
            self.stats["wrong_key"] += 1
            log.warning("fleet: report for %r arrived on %s; not stored", report.robot, key)
            return False
        if not self.table.put(report):
            self.stats["stale_reports"] += 1
            return False
        self.stats["reports"] += 1
        return True

    async def _answer(self, _q: Query) -> bytes:
        self.stats["table_queries"] += 1
        return encode_table(self.table.reports())

    def start(self) -> None:
        """Declare the reports' subscription and the table's queryable. ``travmap fleet``
        says it is ready only after this: a robot that joins at once must find the table."""
        if self._sub is None:
            self._sub = self.bus.subscribe(self.keys.fleet_evidence_all, maxsize=256)
            self.bus.queryable(self.keys.fleet_table, self._answer)
            log.info("fleet: table %s, %s", self.table.path, self.table.counts())

    async def run(self, stop: asyncio.Event) -> None:
        self.start()
        sub = self._sub
        assert sub is not None
        stopper = asyncio.create_task(stop.wait())
        try:
            while not stop.is_set():
                nxt = asyncio.ensure_future(anext(sub))
                done, _ = await asyncio.wait({nxt, stopper}, return_when=asyncio.FIRST_COMPLETED)
                if nxt in done:
                    s = nxt.result()
                    self.handle(s.key, s.payload)
                else:
                    nxt.cancel()
        finally:
            stopper.cancel()
