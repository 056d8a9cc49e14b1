"""Friction learnt from wheel slip, scored: mu per material before and after learning.

"Before" is the VLM's answer (the prior's mean, what the map would use with
no learning); "after" is the mu the map uses at the end (the posterior, or
its quantile, with the safety rules). Both are compared with the scene's
true friction per material. The service names materials by their
fleet-wide canonical name (:meth:`service.friction_cache.FrictionCache.fleet_name`:
"packed snow" -> "snow"); a scene material is matched through its name and
aliases reduced the same way, so "white snow" and "snow" score as snow.
Used by ``travmap demo --json`` (from the service's health gauges
``mu_vlm[...]``/``mu_used[...]``) and ``travmap experiment learning`` (from
the cache itself).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from workers.materials import material_key
from workers.sim.scene import Scene

__all__ = ["canonical_name", "mu_by_material", "mu_from_gauges"]


def canonical_name(name: str) -> str:
    """The fleet-wide name of a material word (the friction cache's ``fleet_name``)."""
    head, conditions = material_key(name)
    return " ".join([*sorted(conditions), head])


def _scene_material(scene: Scene, name: str) -> str | None:
    for m in scene.materials:
        if name in {canonical_name(w) for w in (m.name, *m.aliases)}:
            return m.name
    return None


def mu_from_gauges(gauges: Mapping[str, float]) -> dict[str, tuple[float, float]]:
    """``{fleet name: (mu_vlm, mu_used)}`` from a service health's gauges."""
    out: dict[str, tuple[float, float]] = {}
    for k, v in gauges.items():
        if k.startswith("mu_vlm[") and k.endswith("]"):
            name = k[len("mu_vlm[") : -1]
            used = gauges.get(f"mu_used[{name}]")
            if used is not None:
                out[name] = (float(v), float(used))
    return out


def mu_by_material(scene: Scene, entries: Mapping[str, tuple[float, float]]) -> dict[str, Any]:
    """Score ``{fleet name: (before, after)}`` against the scene's true mu.

    Returns ``materials`` (per scene material seen: ``true``, ``before``,
    ``after``, ``err_before``, ``err_after``: absolute errors; several service
    names of one material are averaged), ``mu_mae_before``/``mu_mae_after``
    (the mean over those materials) and ``unmatched`` (service names no scene
    material has: a VLM word the scene does not know).
    """
    groups: dict[str, list[tuple[float, float]]] = {}
    unmatched: list[str] = []
    for name, pair in entries.items():
        m = _scene_material(scene, name)
        if m is None:
            unmatched.append(name)
        else:
            groups.setdefault(m, []).append(pair)
    truth = dict(zip(scene.material_names, scene.frictions, strict=True))
    per: dict[str, dict[str, float]] = {}
    for m, pairs in groups.items():
        before = sum(p[0] for p in pairs) / len(pairs)
        after = sum(p[1] for p in pairs) / len(pairs)
        per[m] = {
            "true": truth[m],
            "before": round(before, 4),
            "after": round(after, 4),
            "err_before": round(abs(before - truth[m]), 4),
            "err_after": round(abs(after - truth[m]), 4),
        }

    def mean(key: str) -> float | None:
        xs = [v[key] for v in per.values()]
        return round(sum(xs) / len(xs), 4) if xs else None

    out: dict[str, Any] = {
        "materials": per,
        "mu_mae_before": mean("err_before"),
        "mu_mae_after": mean("err_after"),
        "unmatched": sorted(unmatched),
    }
    for k in ("mu_mae_before", "mu_mae_after"):
        v = out[k]
        if v is not None and not math.isfinite(v):
            out[k] = None
    return out
