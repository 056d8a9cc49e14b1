"""Configuration: defaults round-trip through TOML, env overrides, errors name the field."""

from __future__ import annotations

from pathlib import Path

import pytest

from service.cli import main as cli_main
from service.runtime.config import ConfigError, ServiceConfig, load_config


def test_defaults_round_trip_through_toml(tmp_path: Path) -> None:
    text = ServiceConfig().to_toml()
    p = tmp_path / "c.toml"
    p.write_text(text)
    assert load_config(p, environ={}) == ServiceConfig()


def test_file_then_environment_overrides(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("[friction]\nd_max = 8.0\n[service]\nmode = 'paper'\n")
    cfg = load_config(p, environ={"TRAVMAP_FRICTION__D_MAX": "6.5", "TRAVMAP_BUS__ROBOT": "husky"})
    assert cfg.friction.d_max == 6.5
    assert cfg.service.mode == "paper"
    assert cfg.bus.robot == "husky"


@pytest.mark.parametrize(
    ("environ", "field"),
    [
        ({"TRAVMAP_FRICTION__D_MAX": "-1"}, "friction.d_max"),
        ({"TRAVMAP_SERVICE__MODE": "fast"}, "service.mode"),
        ({"TRAVMAP_BUS__ROBOT": "a/b"}, "bus.robot"),
        ({"TRAVMAP_GRID__NOPE": "1"}, "grid.nope"),
    ],
)
def test_bad_values_name_the_field(environ: dict[str, str], field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config(None, environ=environ)


def test_unknown_section_and_bad_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown config section"):
        load_config(None, environ={"TRAVMAP_NOPE__X": "1"})
    bad = tmp_path / "bad.toml"
    bad.write_text("[grid\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad, environ={})
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml", environ={})


def test_config_command_prints_and_checks(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli_main(["config", "--print"]) == 0
    out = capsys.readouterr().out
    assert "[geometry]" in out
    assert "alpha_max_rad = 1.22" in out
    bad = tmp_path / "bad.toml"
    bad.write_text("[trav]\ninterp_radius = 9\n")
    assert cli_main(["config", "--config", str(bad)]) == 2
    assert "trav.interp_radius" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("environ", "field"),
    [
        ({"TRAVMAP_SERVICE__CLOCK_JUMP_S": "0"}, "service.clock_jump_s"),
        ({"TRAVMAP_SERVICE__CLOCK_JUMP_S": "30"}, "clock_jump_s"),  # > pose_buffer_s
        ({"TRAVMAP_SERVICE__HEALTH_POSE_TIMEOUT_S": "-1"}, "service.health_pose_timeout_s"),
        ({"TRAVMAP_SERVICE__HEALTH_WINDOW_S": "0"}, "service.health_window_s"),
        ({"TRAVMAP_VLM__TIMEOUT_FACTOR": "0.5"}, "vlm.timeout_factor"),
        ({"TRAVMAP_VLM__TIMEOUT_MAX_S": "10"}, "timeout_s"),  # below timeout_s = 20
        ({"TRAVMAP_CACHE__MAX_HINTS": "0"}, "cache.max_hints"),
        ({"TRAVMAP_CACHE__RESTORED_STALE_S": "-1"}, "cache.restored_stale_s"),
        ({"TRAVMAP_TRAV__MU_ASSUMED_CONFIDENCE": "1"}, "trav.mu_assumed_confidence"),
    ],
)
def test_reliability_settings_are_validated(environ: dict[str, str], field: str) -> None:
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config(None, environ=environ)


def test_mu_assumed_can_be_unset_from_the_environment() -> None:
    assert ServiceConfig().trav.mu_assumed == 0.4
    cfg = load_config(None, environ={"TRAVMAP_TRAV__MU_ASSUMED": "null"})
    assert cfg.trav.mu_assumed is None
