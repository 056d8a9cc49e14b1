"""deploy/: every file loads with the loader that will read it in the field."""

from __future__ import annotations

import configparser
import json
import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import zenoh
from ruamel.yaml import YAML  # a dependency of rosbags, so always installed

from service import cli
from service.runtime.config import load_config
from service.runtime.keys import Keys

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
ROUTER = DEPLOY / "zenoh" / "router.json5"
_EXAMPLE = re.compile(r"^\s*// BEGIN EXAMPLE (\w+)\n(.*?)^\s*// END EXAMPLE \1\n", re.S | re.M)


# --- ServiceConfig files ----------------------------------------------------------------


def test_edge_and_cloud_configs_load_and_describe_the_split() -> None:
    edge = load_config(DEPLOY / "edge.toml", environ={})
    cloud = load_config(DEPLOY / "cloud.toml", environ={})
    for cfg in (edge, cloud):  # both are clients of the router on their own host
        assert cfg.bus.mode == "client"
        assert cfg.bus.connect == ("tcp/127.0.0.1:7447",)
        assert cfg.bus.multicast_scouting is False
    assert edge.bus.robot == cloud.bus.robot  # the same keys on both sides
    assert edge.service.mode == "improved"
    assert not edge.vlm.base_url.startswith("http://127.0.0.1")  # the VLM is on the GPU box
    assert cloud.vlm.base_url.startswith("http://127.0.0.1:8000/")  # ... which hosts it
    assert edge.vlm.model == cloud.vlm.model


def test_env_overrides_still_apply_on_top_of_the_edge_config() -> None:
    env = {"TRAVMAP_VLM__BASE_URL": "http://10.0.0.5:8000/v1"}
    assert (
        load_config(DEPLOY / "edge.toml", environ=env).vlm.base_url == env["TRAVMAP_VLM__BASE_URL"]
    )


# --- the router config ------------------------------------------------------------------


def _get(cfg: zenoh.Config, key: str) -> Any:
    return json.loads(cfg.get_json(key))


def test_router_json5_loads_in_zenoh() -> None:
    cfg = zenoh.Config.from_file(str(ROUTER))
    assert _get(cfg, "mode") == "router"
    assert _get(cfg, "listen/endpoints") == ["tcp/[::]:7447"]
    assert _get(cfg, "scouting/multicast/enabled") is False
    # The examples are commented out: no TLS, no ACL in the active config.
    assert _get(cfg, "transport/link/tls/enable_mtls") is None
    assert _get(cfg, "access_control/enabled") is False


def test_router_json5_examples_are_valid_zenoh_config_when_uncommented() -> None:
    text = ROUTER.read_text()
    examples = {m.group(1) for m in _EXAMPLE.finditer(text)}
    assert examples == {"tls", "access_control"}

    def uncomment(m: re.Match[str]) -> str:
        return re.sub(r"^(\s*)// ?", r"\1", m.group(2), flags=re.M)

    # Zenoh rejects unknown keys and message kinds, so a misspelt example fails here.
    cfg = zenoh.Config.from_json5(_EXAMPLE.sub(uncomment, text))
    tls = _get(cfg, "transport/link/tls")
    assert tls["enable_mtls"] is True
    for name in ("root_ca_certificate", "listen_certificate", "listen_private_key"):
        assert tls[name], name
    acl = _get(cfg, "access_control")
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    [rule] = acl["rules"]
    assert rule["key_exprs"] == ["travmap/**", "travmap/**/@adv/**"]
    late_joiner = zenoh.KeyExpr("travmap/r1/map/traversability/**/@adv/**")  # its history query
    assert any(zenoh.KeyExpr(k).includes(late_joiner) for k in rule["key_exprs"])
    assert {s["id"] for s in acl["subjects"]} == set(acl["policies"][0]["subjects"])


# --- the secure router's access control -------------------------------------------------

SECURE = DEPLOY / "zenoh" / "router-secure.json5"
Grant = tuple[str, str, str]  # (flow, message, rule key expression)


def _acl() -> dict[str, Any]:
    acl: dict[str, Any] = _get(zenoh.Config.from_file(str(SECURE)), "access_control")
    return acl


def _grants(acl: dict[str, Any]) -> dict[str, set[Grant]]:
    """What each certificate common name is allowed, as Zenoh expands the policies."""
    rules = {r["id"]: r for r in acl["rules"]}
    cns = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    out: dict[str, set[Grant]] = {}
    for policy in acl["policies"]:
        got = {
            (flow, msg, ke)
            for rid in policy["rules"]
            for flow in rules[rid]["flows"]
            for msg in rules[rid]["messages"]
            for ke in rules[rid]["key_exprs"]
        }
        for sid in policy["subjects"]:
            for cn in cns[sid]:
                out.setdefault(cn, set()).update(got)
    return out


def _allows(grants: set[Grant], flow: str, msg: str, key: str) -> bool:
    # Zenoh's ACL allows a message if a rule's key expression *includes* its key
    # (authorization.rs: policy_decision_point, nodes_including); `**` never includes an
    # `@adv` chunk, as KeyExpr.includes shows.
    k = zenoh.KeyExpr(key)
    return any(f == flow and m == msg and zenoh.KeyExpr(ke).includes(k) for f, m, ke in grants)


def test_router_secure_json5_denies_by_default_and_every_rule_is_used() -> None:
    acl = _acl()
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    assert {r["permission"] for r in acl["rules"]} == {"allow"}
    used = {rid for p in acl["policies"] for rid in p["rules"]}
    assert used == {r["id"] for r in acl["rules"]}


def _is_robot(cn: str) -> bool:
    """The nameless robot certificate or a fleet robot's (travmap-robot-<robot>)."""
    return cn == "travmap-robot" or cn.startswith("travmap-robot-")


def _robots(grants: dict[str, set[Grant]]) -> list[str]:
    return sorted(cn.removeprefix("travmap-robot-") for cn in grants if "-robot-" in cn)


def test_a_fleet_robot_writes_only_its_own_evidence_and_the_fleet_node_none() -> None:
    grants = _grants(_acl())
    robots = _robots(grants)
    assert {"carter1", "carter2"} <= set(robots)
    for cn, g in grants.items():
        for name in [*robots, "robot", "phantom"]:
            key = Keys(robot=name).fleet_evidence
            assert _allows(g, "ingress", "put", key) is (cn == f"travmap-robot-{name}"), (cn, key)
        fleet_reader = _is_robot(cn) or cn == "travmap-fleet"
        any_report = Keys(robot="carter1").fleet_evidence_all
        assert _allows(g, "ingress", "declare_subscriber", any_report) is fleet_reader, cn
        assert _allows(g, "egress", "put", Keys(robot="carter2").fleet_evidence) is fleet_reader
        table = Keys().fleet_table
        assert _allows(g, "ingress", "declare_queryable", table) is (cn == "travmap-fleet"), cn
        assert _allows(g, "ingress", "query", table) is _is_robot(cn), cn
    # The fleet node may do nothing but keep the table.
    assert not _allows(grants["travmap-fleet"], "ingress", "put", Keys().health("travmap"))
    assert not _allows(grants["travmap-fleet"], "egress", "put", Keys().map_traversability)


def test_every_per_name_block_is_what_travmap_router_acl_blocks_prints() -> None:
    """The file's robot and worker blocks are service.acl_blocks' (the generator cannot drift)."""
    from service.acl_blocks import acl_entries

    acl = _acl()
    grants = _grants(acl)
    robot_policy = next(p for p in acl["policies"] if p["id"] == "robot")
    for kind, names in (("robot", _robots(grants)), ("worker", _workers(grants))):
        for name in names:
            want = acl_entries(kind, name)  # type: ignore[arg-type]
            for part in ("rules", "subjects", "policies"):
                # Zenoh fills the fields a file leaves out with null: compare the rest.
                have = {x["id"]: {k: v for k, v in x.items() if v is not None} for x in acl[part]}
                for entry in want[part]:
                    assert have.get(entry["id"]) == entry, (kind, name, part)
            if kind == "robot":
                assert f"robot-{name}" in robot_policy["subjects"], name


def test_travmap_router_prints_acl_blocks_and_refuses_a_bad_spec(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from service.cli.router import main as router_main

    parser = cli.build_parser()
    assert router_main(parser.parse_args(["router", "--acl-blocks", "robot:carter3"])) == 0
    out = capsys.readouterr().out
    assert '"key_exprs": ["travmap/fleet/evidence/carter3"]' in out
    assert "travmap-robot-carter3" in out
    assert '"robot-carter3" to the subjects of the policy "robot"' in out
    for bad in ("bot:x", "robot", "robot:a/b"):
        assert router_main(parser.parse_args(["router", "--acl-blocks", bad])) == 2, bad
        assert "--acl-blocks" in capsys.readouterr().err


def _workers(grants: dict[str, set[Grant]]) -> list[str]:
    return sorted(cn.removeprefix("travmap-worker-") for cn in grants if "-worker-" in cn)


def test_only_worker_name_declares_its_token_and_publishes_its_health_and_load() -> None:
    grants = _grants(_acl())
    names = _workers(grants)
    assert {"gpu0", "gpu1", "vlm0"} <= set(names)  # the systemd units' instances
    keys = Keys(robot="r1")
    for cn, g in grants.items():
        for name in [*names, "phantom"]:
            own = cn == f"travmap-worker-{name}"
            token = keys.worker_token(name, "segment", "sim", 2)
            assert _allows(g, "ingress", "liveliness_token", token) is own, (cn, token)
            for key in (keys.health(name), keys.worker_load(name)):
                if not _is_robot(cn):  # the robot publishes the service's health
                    assert _allows(g, "ingress", "put", key) is own, (cn, key)
            for key in (keys.segment_worker(name), keys.recognize_worker(name)):
                assert _allows(g, "ingress", "declare_queryable", key) is own, (cn, key)
        if "-worker-" in cn:
            assert not _allows(g, "ingress", "put", keys.health("travmap")), cn


def test_every_worker_block_is_gpu0s_with_its_own_name() -> None:
    grants = _grants(_acl())
    template = {
        (f, m, ke.replace("/gpu0", "/<name>")) for f, m, ke in grants["travmap-worker-gpu0"]
    }
    for name in _workers(grants):
        mine = {
            (f, m, ke.replace(f"/{name}", "/<name>"))
            for f, m, ke in grants[f"travmap-worker-{name}"]
        }
        assert mine == template, name


def test_readers_may_ask_the_map_publishers_caches_and_writers_may_not() -> None:
    """The AdvancedPublisher/Subscriber keys (zenoh-ext advanced_*.rs) per role."""
    grants = _grants(_acl())
    keys = Keys(robot="r1")
    for layer in (keys.map_traversability, keys.map_slope):
        stream = Keys.stream(layer)
        cache = f"{layer}/@adv/pub/0123456789abcdef0123456789abcdef/7/_"
        reader = [
            ("ingress", "query", f"{stream}/@adv/**"),  # history
            ("ingress", "declare_liveliness_subscriber", f"{stream}/@adv/pub/**"),  # detection
            ("ingress", "declare_subscriber", f"{stream}/@adv/pub/**"),  # heartbeats
            ("ingress", "query", cache),  # a late publisher's cache
            ("egress", "liveliness_token", cache),
            ("egress", "put", cache),
            ("egress", "reply", layer),  # the cached grid
        ]
        publisher = [
            ("ingress", "declare_queryable", cache),
            ("ingress", "liveliness_token", cache),
            ("ingress", "put", cache),
            ("egress", "query", f"{stream}/@adv/**"),
            ("ingress", "reply", layer),
        ]
        for cn, g in grants.items():
            is_reader = _is_robot(cn) or cn == "travmap-monitor"
            for flow, msg, key in reader:
                assert _allows(g, flow, msg, key) is is_reader, (cn, flow, msg, key)
            for flow, msg, key in publisher:
                assert _allows(g, flow, msg, key) is _is_robot(cn), (cn, flow, msg, key)


# --- Nav2 -------------------------------------------------------------------------------


def test_nav2_costmap_is_a_graded_static_layer() -> None:
    doc = YAML(typ="safe").load((DEPLOY / "nav2" / "traversability_costmap.yaml").read_text())
    params = doc["global_costmap"]["global_costmap"]["ros__parameters"]
    # Nav2 reads these from the costmap node, not from under the layer's name.
    assert params["trinary_costmap"] is False
    assert params["lethal_cost_threshold"] == 100
    assert params["track_unknown_space"] is True
    layers = {name: params[name] for name in params["plugins"]}
    [static] = [v for v in layers.values() if v["plugin"] == "nav2_costmap_2d::StaticLayer"]
    assert "trinary_costmap" not in static  # would be ignored there
    assert static["map_subscribe_transient_local"] is True
    assert static["subscribe_to_updates"] is True
    from service.ros2.bridge import Ros2Options

    assert static["map_topic"] == Ros2Options().topic  # where travmap serve --ros2 publishes


# --- systemd ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("unit", "command"),
    [
        ("travmap-router.service", "router"),
        ("travmap-serve.service", "serve"),
        ("travmap-worker-segment@.service", "worker"),
        ("travmap-worker-recognize.service", "worker"),
    ],
)
def test_systemd_units_stop_cleanly_and_run_a_real_command(unit: str, command: str) -> None:
    parser = configparser.ConfigParser(interpolation=None, strict=True)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # keys are case-sensitive
    parser.read_string((DEPLOY / "systemd" / unit).read_text())
    svc = parser["Service"]
    assert svc["Restart"] == "on-failure"
    assert svc["KillSignal"] == "SIGINT"
    assert svc["TimeoutStopSec"] == "5"
    assert parser["Install"]["WantedBy"] == "multi-user.target"
    argv = shlex.split(svc["ExecStart"])
    assert argv[0].endswith("/bin/travmap")
    # $ROUTER_ARGS (from the EnvironmentFile) expands to nothing when unset.
    words = [a for a in argv[1:] if not a.startswith("$")]
    args = cli.build_parser(cli._command_module(words)).parse_args(words)  # as `travmap` does
    assert args.command == command
    assert callable(args.func)


# --- the README ---------------------------------------------------------------------------


def test_readme_names_only_keys_that_exist() -> None:
    text = (DEPLOY / "README.md").read_text()
    keys = Keys()
    per_worker = {
        keys.segment_worker("<name>"), keys.recognize_worker("<name>"),
        keys.worker_load("<name>"), keys.worker_loads,
    }  # fmt: skip
    known = set(keys.all_keys().values()) | {keys.workers, keys.health("travmap")} | per_worker
    named = set(re.findall(r"`(travmap/robot/[^`\s(]+)`", text))
    assert keys.segment_worker("<name>") in named  # the big one crossing the link
    assert named <= known, named - known
