"""The slip pipeline: wheel odometry + the localised pose -> friction evidence.

For each ``sensors/odom`` message (a :class:`~schemas.messages.Twist` in the
base frame) it takes the base's pose at that stamp from tf, reads the map
under the robot (the friction layer's material, and the surface's pitch
along the heading from the height layer), and feeds
:class:`workers.traction.TractionEstimator`. Each window's evidence goes to
the friction cache under the material's fleet-wide name; when the material's
used mu moves, the cells of that material take it at once
(:meth:`~workers.terrain_map.TerrainMap.set_material_mu`), so fusion
republishes them in the next grid. A slide is logged and counted
(``slides``), and the material's mu is pinned to what the slide measured.
``sensors/cmd_vel`` is kept to tell a commanded stop: sliding while told to
stand still is a slide whatever the wheels do.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from typing import Any

from schemas.messages import Twist
from service.pipelines.context import Runtime
from workers.traction import TractionEstimator, TractionParams

__all__ = ["SlipPipeline"]

log = logging.getLogger(__name__)

#: Counters the health message shows from the start.
SLIP_COUNTERS = (
    "odom", "slip_evidence", "slides", "mu_updates", "odom_no_pose", "odom_off_map",
    "odom_straddling",
)  # fmt: skip


class SlipPipeline:
    """Owns ``sensors/odom`` and ``sensors/cmd_vel``; writes the cache's evidence."""

    def __init__(
        self,
        rt: Runtime,
        params: TractionParams,
        *,
        on_evidence: Callable[[], None] | None = None,
        footprint_m: float = 0.15,
    ) -> None:
        self.rt = rt
        self.params = params
        #: m: a sample counts for a material only when the map has that material this
        #: far ahead of and behind the base origin too (config ``learning.footprint_m``).
        self.footprint_m = footprint_m
        self.estimator = TractionEstimator(params)
        self.on_evidence = on_evidence
        self.cmd_v: float | None = None
        self._used: dict[int, float] = {}
        for c in SLIP_COUNTERS:
            rt.stats.setdefault(c, 0)

    async def handle_odom(self, msg: Twist) -> None:
        rt = self.rt
        rt.stats["odom"] += 1
        # Exactly at the stamp (interpolated between the poses around it): the velocity
        # comes from these positions, and the nearest pose would bias it.
        T = await rt.wait_pose(msg.frame, msg.stamp_ns, bracketed=True)
        if T is None:
            rt.stats["odom_no_pose"] += 1
            return
        pos, fwd = T[:3, 3], T[:3, 0]
        x, y = float(pos[0]), float(pos[1])
        heading = (float(fwd[0]), float(fwd[1]))
        half = self.footprint_m
        (material, pitch), wheels = await rt.in_map(
            lambda: (
                rt.map.ground_under(x, y, heading),
                rt.map.materials_along(x, y, heading, (-half, half)) if half > 0 else [],
            )
        )
        if material < 0 or not math.isfinite(pitch):
            rt.stats["odom_off_map"] += 1
            self.estimator.reset()
            return
        if any(m >= 0 and m != material for m in wheels):
            # The wheels stand on two materials (a ramp's foot): the traction this
            # window measures is neither's. The sample makes its window "mixed". An
            # unknown cell (-1: friction not seen there yet) is no sign of a boundary.
            rt.stats["odom_straddling"] += 1
            material = -1
        ev = self.estimator.observe(
            msg.stamp_ns * 1e-9, pos, fwd, float(msg.linear[0]), pitch, material
        )
        if ev is None:
            return
        if self.cmd_v is not None and abs(self.cmd_v) < 0.01 and ev.kind == "saturated":
            ev = dataclasses.replace(ev, slide=True)
        cache = rt.cache
        if ev.material not in cache.materials:
            return  # the map's material is not (or no longer) in the cache: nothing to learn on
        cache.add_evidence(ev.material, ev, self.params)
        rt.stats["slip_evidence"] += 1
        post = cache.posterior_of(ev.material, self.params)
        if ev.slide:
            rt.stats["slides"] += 1
            rt.warn.warning(
                "slide",
                cache.fleet_name(ev.material),
                f"the robot slid on {cache.fleet_name(ev.material)!r} "
                f"(mu {ev.u:.2f}, pitch {math.degrees(ev.alpha):.1f} deg): lethal at that slope",
            )
        await self._apply(ev.material, post.used)
        if self.on_evidence is not None:
            self.on_evidence()

    async def _apply(self, material: int, used: float) -> None:
        """Put a material's new mu into the map when it moved by more than 0.005."""
        last = self._used.get(material, self.rt.cache.materials[material].mu)
        if abs(used - last) <= 0.005:
            return
        self._used[material] = used
        rt = self.rt
        rt.stats["mu_updates"] += 1
        window = await rt.apply("slip mu", lambda: rt.map.set_material_mu(material, used))
        if window is not None and not window.empty:
            rt.fusion_wake.set()

    async def refresh(self, names: set[str]) -> None:
        """The fleet changed these materials' evidence: apply their new mu."""
        cache = self.rt.cache
        for mid in list(cache.materials):
            if cache.fleet_name(mid) in names:
                await self._apply(mid, cache.posterior_of(mid, self.params).used)

    async def run_odom(self, sub: Any) -> None:
        rt = self.rt
        async for sample in sub:
            msg = rt.decode(sample, Twist)
            if msg is not None:
                await self.handle_odom(msg)

    async def run_cmd(self, sub: Any) -> None:
        rt = self.rt
        async for sample in sub:
            msg = rt.decode(sample, Twist)
            if msg is not None:
                self.cmd_v = float(msg.linear[0])
