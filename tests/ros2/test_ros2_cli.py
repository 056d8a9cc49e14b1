"""The --ros2 options: parsing, defaults, the bus they imply, and forwarding to a child."""

from __future__ import annotations

import argparse

import pytest

from service.cli.serve import add_parser, apply_cli_overrides
from service.ros2.cli import RMW_ZENOH_ROUTER, add_ros2_arguments, ros2_argv, ros2_options
from service.runtime.config import ServiceConfig


def serve_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    return parser.parse_args(["serve", *argv])


def test_ros2_joins_rmw_zenohs_router_as_a_client_unless_told_otherwise() -> None:
    cfg = apply_cli_overrides(ServiceConfig(), serve_args("--ros2"))
    assert cfg.bus.mode == "client"
    assert tuple(cfg.bus.connect) == (RMW_ZENOH_ROUTER,)
    cfg = apply_cli_overrides(ServiceConfig(), serve_args("--ros2", "--zenoh-connect", "tcp/h:1"))
    assert tuple(cfg.bus.connect) == ("tcp/h:1",)
    cfg = apply_cli_overrides(ServiceConfig(), serve_args())
    assert tuple(cfg.bus.connect) == ()


def test_options_and_their_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    assert ros2_options(serve_args()) is None
    monkeypatch.setenv("ROS_DOMAIN_ID", "12")
    o = ros2_options(serve_args("--ros2", "--ros-namespace", "robot1", "--ros-lidar-topic", ""))
    assert (o.domain, o.namespace, o.topic, o.lidar_topic, o.ingest) == (
        12, "robot1", "/traversability", "", True
    )  # fmt: skip
    o = ros2_options(serve_args("--ros2", "--ros-domain", "3", "--ros-no-ingest"))
    assert (o.domain, o.ingest) == (3, False)


def test_bad_values_are_usage_errors(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        serve_args("--ros2", "--ros-domain", "300")
    assert "0..232" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        serve_args("--ros2", "--ros-full-hz", "0")


def test_forwarded_to_a_child_without_ingest() -> None:
    parser = argparse.ArgumentParser()
    add_ros2_arguments(parser, ingest=False)
    args = parser.parse_args(["--ros2", "--ros-topic", "/trav", "--ros-grid-map"])
    argv = ros2_argv(args, ingest=False)
    assert argv[:3] == ["--ros2", "--ros-topic", "/trav"]
    assert "--ros-no-ingest" in argv
    assert "--ros-grid-map" in argv
    back = ros2_options(serve_args(*argv))
    assert (back.topic, back.grid_map, back.ingest) == ("/trav", True, False)
    assert ros2_argv(parser.parse_args([])) == []
