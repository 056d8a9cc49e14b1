"""Per-name access-control entries for ``deploy/zenoh/router-secure.json5``.

Zenoh's ACL (eclipse-zenoh 1.10) cannot put a certificate's name into a key
expression: a rule has only literal ``key_exprs`` (it refuses
``key_expr_templates``; eclipse-zenoh/zenoh#2662 proposes
``${cert_common_name}`` and is not released). So "robot R writes only its own
evidence" and "worker W publishes only its own health" are one rule, one
subject and one policy per name. This module writes those entries for a
name, exactly as the deploy file has them for ``carter1``/``carter2`` and
``gpu0``/``gpu1``/``vlm0``; ``travmap router --acl-blocks robot:NAME
worker:NAME`` prints them to paste (tests/test_deploy.py checks the file's
blocks equal these).

Kinds:

* ``robot``: a fleet robot ``travmap serve --robot NAME`` with the
  certificate CN ``travmap-robot-NAME``: put on
  ``travmap/fleet/evidence/NAME`` only. Its subject must also be added to the
  ``robot`` policy's ``subjects`` (everything else a robot may).
* ``worker``: ``travmap worker ... --name NAME`` with the CN
  ``travmap-worker-NAME``: serve ``perception/segment|recognize/NAME``, hold
  its token ``perception/workers/NAME/...``, publish ``health/NAME`` and
  ``perception/load/NAME``.
"""

from __future__ import annotations

import json
from typing import Any, Final, Literal

from service.runtime.keys import validate_chunk

__all__ = ["KINDS", "AclEntries", "acl_entries", "format_entries", "parse_spec"]

Kind = Literal["robot", "worker"]
KINDS: Final[tuple[Kind, ...]] = ("robot", "worker")
#: What every fleet robot's subject must be added to (its shared rules).
ROBOT_POLICY: Final = "robot"

AclEntries = dict[str, list[dict[str, Any]]]  # "rules" / "subjects" / "policies"


def _rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages,
            "key_exprs": keys}  # fmt: skip


def acl_entries(kind: Kind, name: str) -> AclEntries:
    """The rules, subject and policy of robot or worker ``name`` (one key chunk)."""
    validate_chunk(f"{kind} name", name)
    if kind == "robot":
        sid = f"robot-{name}"
        rules = [_rule(f"{sid}-reports", ["ingress"], ["put"],
                       [f"travmap/fleet/evidence/{name}"])]  # fmt: skip
        cn = f"travmap-robot-{name}"
    elif kind == "worker":
        sid = f"worker-{name}"
        rules = [
            _rule(f"{sid}-serves", ["ingress"], ["declare_queryable", "reply"],
                  [f"travmap/*/perception/segment/{name}",
                   f"travmap/*/perception/recognize/{name}"]),
            _rule(f"{sid}-announces", ["ingress"], ["liveliness_token"],
                  [f"travmap/*/perception/workers/{name}/**"]),
            _rule(f"{sid}-publishes", ["ingress"], ["put"],
                  [f"travmap/*/health/{name}", f"travmap/*/perception/load/{name}"]),
        ]  # fmt: skip
        cn = f"travmap-worker-{name}"
    else:
        msg = f"ACL block kind must be one of {', '.join(KINDS)}, got {kind!r}"
        raise ValueError(msg)
    shared = ["worker-is-asked"] if kind == "worker" else []
    policy = {"id": sid, "rules": [*shared, *(r["id"] for r in rules)], "subjects": [sid]}
    return {"rules": rules, "subjects": [{"id": sid, "cert_common_names": [cn]}],
            "policies": [policy]}  # fmt: skip


def parse_spec(spec: str) -> tuple[Kind, str]:
    """``"robot:carter3"`` -> ``("robot", "carter3")``; ``ValueError`` naming what is wrong."""
    kind, sep, name = spec.partition(":")
    if not sep or kind not in KINDS:
        msg = f"{spec!r}: expected KIND:NAME with KIND one of {', '.join(KINDS)} (robot:carter3)"
        raise ValueError(msg)
    validate_chunk(f"{spec!r}: name", name)
    return kind, name  # type: ignore[return-value]


def format_entries(kind: Kind, name: str) -> str:
    """The entries as JSON5 text to paste into the file's three lists, with where each goes."""
    e = acl_entries(kind, name)
    sid = e["subjects"][0]["id"]
    lines = [f"// --- {kind} {name}: paste each part into access_control's list of that name"]
    for part in ("rules", "subjects", "policies"):
        lines.append(f"// {part}:")
        lines.extend(json.dumps(x) + "," for x in e[part])
    if kind == "robot":
        lines.append(f'// and add "{sid}" to the subjects of the policy "{ROBOT_POLICY}".')
    cn = e["subjects"][0]["cert_common_names"][0]
    lines.append(f"// Its certificate's common name: {cn}")
    return "\n".join(lines)
