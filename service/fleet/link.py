"""A robot's link to the fleet: report its own evidence, merge the others'.

On start it asks the fleet node's table once (robots that drove before this
one joined); then it listens to every robot's reports. Each report replaces
that robot's evidence in the :class:`~service.friction_cache.FrictionCache`
(its own echo is ignored), so merging never counts an observation twice.
It publishes this robot's whole evidence when it changed, at most every
``period_s`` (seconds, the service clock).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable

from service.fleet.wire import FleetReport, decode_report, decode_table, encode_report
from service.friction_cache import FrictionCache
from service.runtime.bus import Bus, BusError, Publisher, Subscription
from service.runtime.keys import Keys

__all__ = ["FleetLink"]

log = logging.getLogger(__name__)


class FleetLink:
    """The robot's side of the fleet. ``on_change(names)`` hears which materials moved."""

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        cache: FrictionCache,
        *,
        period_s: float = 0.5,
        on_change: Callable[[set[str]], None] | None = None,
    ) -> None:
        self.bus = bus
        self.keys = keys
        self.cache = cache
        self.period_s = period_s
        self.on_change = on_change
        self.stats: Counter[str] = Counter()
        self._pub: Publisher | None = None
        self._sub: Subscription | None = None
        self._last_sent_s: float | None = None
        self._sent_n: dict[str, int] = {}

    async def start(self, *, table_timeout_s: float = 2.0) -> None:
        self._pub = self.bus.publisher(self.keys.fleet_evidence)
        self._sub = self.bus.subscribe(self.keys.fleet_evidence_all, maxsize=64)
        try:
            replies = await self.bus.get(self.keys.fleet_table, timeout_s=table_timeout_s)
        except BusError as exc:
            log.warning("fleet: table query failed (%s); starting from this robot's own", exc)
            return
        for r in replies:
            if not r.ok:
                continue
            try:
                reports = decode_table(r.payload)
            except ValueError as exc:
                self.stats["bad_table"] += 1
                log.warning("fleet: bad table reply: %s", exc)
                continue
            for rep in reports:
                self.merge(rep)
            self.stats["table_loads"] += 1

    def merge(self, report: FleetReport) -> set[str]:
        """Take another robot's report; the material names whose evidence changed."""
        if report.robot == self.cache.robot:
            return set()
        changed = {
            name for name, ev in report.materials.items()
            if self.cache.set_remote_evidence(report.robot, name, ev)
        }  # fmt: skip
        self.stats["merged"] += 1
        if changed and self.on_change is not None:
            self.on_change(changed)
        return changed

    def take(self, key: str, payload: bytes) -> bool:
        """One report from the bus; True when it was merged."""
        try:
            rep = decode_report(payload)
        except ValueError as exc:
            self.stats["bad_reports"] += 1
            log.debug("fleet: bad report on %s: %s", key, exc)
            return False
        if rep.robot != key.rsplit("/", 1)[-1]:
            self.stats["wrong_key"] += 1
            return False
        self.merge(rep)
        return True

    async def listen(self) -> None:
        """Merge reports as they come, until the subscription closes (:meth:`close`)."""
        if self._sub is None:
            msg = "FleetLink.listen before start"
            raise RuntimeError(msg)
        async for s in self._sub:
            self.take(s.key, s.payload)

    def publish(self, now_s: float, *, force: bool = False) -> bool:
        """Send this robot's evidence if it changed and ``period_s`` has passed."""
        if self._pub is None:
            return False
        own = self.cache.own_evidence()
        counts = {n: ev.n for n, ev in own.items()}
        if not own or (counts == self._sent_n and not force):
            return False
        if (
            not force
            and self._last_sent_s is not None
            and now_s - self._last_sent_s < self.period_s
        ):
            return False
        self._pub.put(
            encode_report(FleetReport(robot=self.cache.robot, stamp_s=now_s, materials=own))
        )
        self._last_sent_s = now_s
        self._sent_n = counts
        self.stats["sent"] += 1
        return True

    def close(self) -> None:
        for e in (self._pub, self._sub):
            if e is not None:
                e.close()
