"""One typed configuration for the whole service, validated at load.

Sources, later wins: the defaults below, a TOML file (``--config FILE``),
then environment variables ``TRAVMAP_<SECTION>__<FIELD>`` (for example
``TRAVMAP_FRICTION__D_MAX=8``). Values are validated by pydantic; a bad value
raises :class:`ConfigError` naming the field. ``travmap config --print``
dumps the defaults as TOML.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from schemas.limits import MessageLimits

__all__ = [
    "BusSection",
    "CacheSection",
    "ConfigError",
    "FrictionSection",
    "GeometrySection",
    "GridSection",
    "LimitsSection",
    "SegmenterSection",
    "ServiceConfig",
    "ServiceSection",
    "StoreSection",
    "TravSection",
    "VLMSection",
    "load_config",
]

ENV_PREFIX = "TRAVMAP_"


class ConfigError(ValueError):
    """A configuration value or file is invalid; the message names the field."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class GridSection(_Section):
    """The global map: square cells in the world frame, grown in tiles."""

    resolution: float = Field(0.25, gt=0, description="cell edge, m (paper: 0.25)")
    tile_cells: int = Field(64, gt=0, description="cells per tile edge; the map grows by tiles")
    max_extent_m: float = Field(
        400.0, gt=0, description="side of the resident map window, m; past it the window slides"
    )
    max_resident_mb: float | None = Field(
        None, gt=0, description="bound on the resident map layers, MB (unset: max_extent_m only)"
    )
    tile_store: str = Field(
        "", description="folder for tiles that leave the resident window (empty: keep in memory)"
    )
    frame: str = Field("map", min_length=1, description="world frame id")


class GeometrySection(_Section):
    """Slope from LiDAR (METHOD.md §1, eqs. 1-3)."""

    alpha_max_rad: float = Field(1.22, gt=0, le=math.pi / 2, description="max traversable angle")
    neighbour_radius: int = Field(1, ge=0, le=3, description="cells fused around each cell")
    min_points: int = Field(6, ge=3, description="points needed for a plane in the neighbourhood")
    max_weight: float = Field(500.0, gt=0, description="cap on a cell's point count (decay)")
    fusion_max_dz: float = Field(
        0.2, gt=0, description="neighbours this far off the centre's plane, m, are not fused"
    )
    fusion_bend_rad: float = Field(
        math.radians(20.0),
        ge=0,
        lt=math.pi / 2,
        description="bend between cells still one surface; tolerance max(dz, res tan(bend))",
    )
    max_range_m: float = Field(
        20.0, gt=0, description="points farther from the LiDAR are dropped, m (sparse beyond)"
    )
    min_spread_cells: float = Field(
        0.15, ge=0, description="a fit needs points spread this many cells across (not one ring)"
    )
    vertical_filter: bool = Field(
        True, description="keep points on vertical faces out of the plane fits (beyond the paper)"
    )
    min_range_m: float = Field(
        0.5, ge=0, description="points nearer (the robot itself) are dropped, m"
    )


class FrictionSection(_Section):
    """Friction from images (METHOD.md §2-3, eqs. 4-10)."""

    mu_max: float = Field(1.5, gt=0, description="highest anticipated friction (eq. 7)")
    d_max: float = Field(10.0, gt=0, description="pixels deeper than this are not projected, m")
    conf_eps: float = Field(0.02, gt=0, lt=0.5, description="confidences clamped to [eps, 1-eps]")
    pixel_stride: int = Field(2, ge=1, description="project every n-th pixel in u and v")
    surface_check: bool = Field(
        True, description="drop pixels off the LiDAR surface, e.g. walls (beyond the paper)"
    )
    surface_tol: float = Field(0.1, gt=0, description="how far off the surface a pixel may lie, m")
    depth_edge_rel: float | None = Field(
        0.25,
        gt=0,
        description=(
            "improved mode: pixels near a depth jump of more than this fraction are not "
            "projected (a mask bleeding across an occlusion edge; beyond the paper); "
            "unset = project them"
        ),
    )
    depth_edge_px: int = Field(
        2, ge=0, description="how far from a depth jump pixels are dropped, pixels"
    )


class TravSection(_Section):
    """Traversability (eqs. 11-15) and interpolation (eqs. 16-18)."""

    mu_assumed: float | None = Field(
        0.4,
        ge=0,
        description=(
            "improved mode: friction mu assumed (conservative) where slope is known but "
            "friction is not; such cells are marked 'assumed'; unset = leave them unknown. "
            "Paper mode never assumes"
        ),
    )
    mu_assumed_confidence: float = Field(
        0.1,
        gt=0,
        lt=1,
        description="confidence (0..1) of an assumed-friction cell: low, on purpose",
    )
    step_lethal_m: float | None = Field(
        0.15,
        gt=0,
        description=(
            "improved mode: a cell whose step (height range beyond the plane's rise) exceeds "
            "this many metres is lethal, as the robot cannot drive over it; unset = off. "
            "Paper mode never"
        ),
    )
    interpolation: bool = Field(True, description="fill unknown cells from measured neighbours")
    interp_radius: int = Field(2, ge=1, le=3, description="half-size of the window (2 = 5x5)")
    interp_beside_lethal: bool = Field(
        False,
        description=(
            "improved mode: also fill an unknown cell beside a lethal one from its neighbours' "
            "mean (the paper's eqs. 16-18 do); off = leave it unknown, as a lethal cell marks "
            "a change the mean would hide. Paper mode always fills"
        ),
    )
    publish_min_interval_s: float = Field(
        0.0, ge=0, description="fusion publishes at most this often (0: on every change)"
    )


class CacheSection(_Section):
    """The friction cache that keeps the VLM off the critical path."""

    path: str | None = Field(
        None, description="JSON file the cache persists to; unset = memory only"
    )
    continuity: Literal["canonical", "paper", "off"] = Field(
        "canonical",
        description="material identity: canonical names+aliases, the paper's shared word, or none",
    )
    mu_window: int = Field(
        8, ge=1, description="VLM answers averaged per material (1 = keep the first)"
    )
    max_prompts: int = Field(
        6, ge=1, description="materials segmented per frame, most recent first"
    )
    stale_s: float = Field(
        30.0, gt=0, description="a material unseen for this long is not prompted, s"
    )
    restored_stale_s: float = Field(
        600.0,
        ge=0,
        description="materials read from the file are prompted for this long after start-up, s",
    )
    max_hints: int = Field(
        5, ge=1, description="known materials listed in a VLM prompt, most relevant first"
    )


class VLMSection(_Section):
    """The material recognizer: an OpenAI-compatible Chat Completions endpoint."""

    base_url: str = Field("http://127.0.0.1:8000/v1", description="endpoint, up to /v1")
    model: str = Field("gpt-4.1-mini", min_length=1)
    api_key_env: str = Field(
        "OPENAI_API_KEY",
        description="environment variable holding the key; unset variable = no key sent",
    )
    api_key_file: str | None = Field(
        None,
        description="file holding the key (e.g. a mounted secret); wins over api_key_env",
    )
    allow_insecure_key: bool = Field(
        False,
        description="allow sending the key over plain http to a host other than loopback",
    )
    timeout_s: float = Field(
        20.0, gt=0, description="first per-attempt timeout, before any latency is observed, s"
    )
    timeout_min_s: float = Field(5.0, gt=0, description="the adaptive timeout's floor, s")
    timeout_max_s: float = Field(
        120.0, gt=0, description="the adaptive timeout's ceiling (a slow endpoint's limit), s"
    )
    timeout_factor: float = Field(
        2.0, ge=1, description="adaptive timeout = factor x p90 of recent latencies"
    )
    timeout_window: int = Field(
        20, ge=1, description="recent request latencies the adaptive timeout looks at"
    )
    max_retries: int = Field(3, ge=0)
    max_in_flight: int = Field(1, ge=1, description="VLM requests in flight at once")
    refresh_distance_m: float = Field(
        3.0, gt=0, description="ask again after the robot moved this far"
    )
    refresh_unexplained: float = Field(
        0.25, gt=0, le=1, description="ask again when this fraction of ground pixels has no mask"
    )
    refresh_image_change: float = Field(
        0.35, gt=0, description="ask again when the colour histogram changed this much (0..2)"
    )
    stale_s: float = Field(20.0, gt=0, description="ask again when the last answer is this old")
    min_interval_s: float = Field(1.0, ge=0, description="never ask more often than this, s")
    via: Literal["http", "bus"] = Field(
        "http",
        description="http: call base_url from the service; bus: recognize workers "
        "(`travmap worker recognize`) hold the link and the key",
    )

    @model_validator(mode="after")
    def _timeouts_ordered(self) -> VLMSection:
        if not self.timeout_min_s <= self.timeout_max_s:
            msg = (
                f"timeout_min_s ({self.timeout_min_s}) must be <= timeout_max_s "
                f"({self.timeout_max_s})"
            )
            raise ValueError(msg)
        if not self.timeout_s <= self.timeout_max_s:
            msg = f"timeout_s ({self.timeout_s}) must be <= timeout_max_s ({self.timeout_max_s})"
            raise ValueError(msg)
        return self


class SegmenterSection(_Section):
    """The segmenter (SAM3 or the simulator), reached as a Zenoh queryable."""

    timeout_s: float = Field(5.0, gt=0, description="deadline per request, retry included, s")
    max_in_flight: int = Field(2, ge=1, description="segmentation requests in flight at once")
    transport: Literal["jpeg", "raw"] = Field(
        "jpeg", description="frame in the request: jpeg (uplink, ~20x smaller) or raw (loopback)"
    )
    jpeg_quality: int = Field(90, ge=1, le=100, description="JPEG quality of the request frame")


class BusSection(_Section):
    """The Zenoh session."""

    robot: str = Field("robot", min_length=1, description="keys live under travmap/<robot>/")
    mode: Literal["peer", "client", "router"] = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    tls_root_ca: str | None = Field(None, description="PEM: the CA that verifies the router")
    tls_cert: str | None = Field(None, description="PEM: this process's certificate (mutual TLS)")
    tls_key: str | None = Field(None, description="PEM: the private key of tls_cert")

    @field_validator("robot")
    @classmethod
    def _robot_is_a_key_chunk(cls, v: str) -> str:
        if any(c in v for c in "/*$#?") or v.strip() != v:
            msg = f"robot name must be one key chunk without / * $ # ?, got {v!r}"
            raise ValueError(msg)
        return v


class ServiceSection(_Section):
    """The orchestrator."""

    mode: Literal["improved", "paper"] = Field(
        "improved", description="'paper' waits for the VLM per image"
    )
    pose_buffer_s: float = Field(10.0, gt=0, description="pose history kept for lookups, s")
    pose_tolerance_s: float = Field(
        0.05, ge=0, description="a sensor frame needs a pose this close, s"
    )
    pose_wait_s: float = Field(
        0.05, ge=0, description="a sensor frame waits this long for its pose to arrive, s"
    )
    pose_max_abs_m: float = Field(
        1e6, gt=0, description="a transform further than this from its frame's origin is refused, m"
    )
    pose_max_jump_m: float = Field(
        20.0,
        gt=0,
        description=(
            "a pose further than this (plus pose_max_speed_m_s times the time between) from "
            "its edge's last is refused, m"
        ),
    )
    pose_max_speed_m_s: float = Field(
        30.0, ge=0, description="the fastest the robot's pose may move (see pose_max_jump_m), m/s"
    )
    pose_confirm_n: int = Field(
        5,
        ge=1,
        description=(
            "this many refused poses in a row that agree with each other are a relocalisation, "
            "and are taken"
        ),
    )
    lidar_queue: int = Field(
        8,
        ge=1,
        description="LiDAR scans buffered, oldest dropped (8: a 400 ms stall at 20 Hz loses none)",
    )
    camera_queue: int = Field(1, ge=1, description="camera frames buffered (oldest dropped)")
    clock_jump_s: float = Field(
        1.0,
        gt=0,
        description=(
            "a stamp this much older than the newest seen is a clock jump back (bag loop, "
            "simulator restart): pose buffer, camera pairing and grid stamp start over, s"
        ),
    )
    health_period_s: float = Field(1.0, gt=0, description="health is published this often, s")
    health_pose_timeout_s: float = Field(
        2.0, gt=0, description="health is degraded when no pose arrived for this long, s"
    )
    health_window_s: float = Field(
        10.0,
        gt=0,
        description="health looks at failures and drops that rose within this window, s",
    )
    slope_publish_hz: float = Field(
        20.0, gt=0, description="map/slope at most this often (above the LiDAR rate: every scan)"
    )
    friction_publish_hz: float = Field(5.0, gt=0, description="map/friction at most this often")
    confidence_publish_hz: float = Field(2.0, gt=0, description="map/confidence at most this often")
    full_grid_hz: float = Field(
        1.0,
        gt=0,
        description=(
            "full map/<layer> grids this often; the updates in between go out as changed "
            "windows on map/<layer>/window"
        ),
    )

    @model_validator(mode="after")
    def _jump_within_history(self) -> ServiceSection:
        # A step back within the pose history is an out-of-order pose, not a jump.
        if self.clock_jump_s > self.pose_buffer_s:
            msg = (
                f"clock_jump_s ({self.clock_jump_s}) must be <= pose_buffer_s "
                f"({self.pose_buffer_s})"
            )
            raise ValueError(msg)
        return self


class LearningSection(_Section):
    """Friction from wheel slip (workers.traction; docs/DESIGN.md "Friction from wheel slip")."""

    enabled: bool = Field(
        True, description="learn mu from sensors/odom (no odometry: the VLM's mu, unchanged)"
    )
    quantile: float | None = Field(
        None, gt=0, lt=1, description="posterior quantile the map uses (0.1: conservative); "
        "unset: the posterior mean",
    )  # fmt: skip
    max_raise: float = Field(
        0.25, ge=0, description="most that evidence may raise mu above the VLM's answer"
    )
    raise_quantile: float = Field(
        0.05, gt=0, lt=0.5,
        description="above the VLM's answer, mu rises no higher than this posterior quantile",
    )  # fmt: skip
    min_obs_to_raise: int = Field(
        3, ge=1, description="observations before evidence may raise mu above the VLM's answer"
    )
    rolling_resistance: float = Field(0.02, ge=0, lt=0.5, description="c_rr of the wheels")
    slip_s0: float = Field(0.08, gt=0, description="slip curve scale s0: u = mu tanh(s / s0)")
    window_s: float = Field(0.5, gt=0, description="one piece of evidence per window, s")
    footprint_m: float = Field(
        0.15, ge=0, description="evidence is taken only where the map's material is the same "
        "this far ahead of and behind the base, m: half the wheelbase of a real robot; the "
        "default, half a 0.25 m cell plus the pose's error, suits a point contact (the "
        "simulator's); 0: the base alone",
    )  # fmt: skip
    fleet: bool = Field(
        False, description="share evidence on travmap/fleet/evidence/<robot>, merge the others'"
    )
    fleet_period_s: float = Field(1.0, gt=0, description="at most one fleet report per period, s")

    def traction_params(self) -> Any:
        from workers.traction import TractionParams

        return TractionParams(
            rolling_resistance=self.rolling_resistance,
            slip_s0=self.slip_s0,
            window_s=self.window_s,
            min_obs_to_raise=self.min_obs_to_raise,
            max_raise=self.max_raise,
            raise_quantile=self.raise_quantile,
            quantile=self.quantile,
        )


class StoreSection(_Section):
    """What the service keeps on disk across restarts."""

    snapshot_path: str | None = Field(
        None,
        description="file the map and friction cache are snapshotted to; unset = no snapshots",
    )
    snapshot_period_s: float = Field(
        30.0, gt=0, description="snapshot at most this often while the map changes, s"
    )


class LimitsSection(_Section):
    """Size limits on every message read off the bus (a bad one is counted and skipped)."""

    max_bytes: int = Field(64 << 20, ge=1, description="encoded size of one message, bytes")
    max_points: int = Field(2_000_000, ge=1, description="points in one cloud")
    max_pixels: int = Field(4096 * 4096, ge=1, description="pixels (H*W) in one image")
    max_grid_cells: int = Field(16_000_000, ge=1, description="cells in one grid layer")
    max_prompts: int = Field(16, ge=1, description="prompts (and masks) per segmentation")
    max_string: int = Field(256, ge=1, description="characters in any name, frame id or prompt")
    max_entries: int = Field(512, ge=1, description="health entries, materials, point fields")
    log_period_s: float = Field(
        5.0, ge=0, description="one warning per key and reason per period, with a count"
    )

    def message_limits(self) -> MessageLimits:
        return MessageLimits(**self.model_dump(exclude={"log_period_s"}))


class ServiceConfig(_Section):
    grid: GridSection = GridSection()
    geometry: GeometrySection = GeometrySection()
    friction: FrictionSection = FrictionSection()
    trav: TravSection = TravSection()
    cache: CacheSection = CacheSection()
    vlm: VLMSection = VLMSection()
    segmenter: SegmenterSection = SegmenterSection()
    bus: BusSection = BusSection()
    service: ServiceSection = ServiceSection()
    limits: LimitsSection = LimitsSection()
    store: StoreSection = StoreSection()
    learning: LearningSection = LearningSection()

    @model_validator(mode="after")
    def _assumed_mu_in_range(self) -> ServiceConfig:
        mu = self.trav.mu_assumed
        if mu is not None and mu > self.friction.mu_max:
            msg = f"trav.mu_assumed ({mu}) must be <= friction.mu_max ({self.friction.mu_max})"
            raise ValueError(msg)
        return self

    def replace(self, **sections: Mapping[str, Any]) -> ServiceConfig:
        """A copy with some fields of some sections changed (validated)."""
        data = self.model_dump()
        for name, values in sections.items():
            if name not in data:
                msg = f"unknown config section {name!r}"
                raise ConfigError(msg)
            data[name].update(values)
        return _validate(data, source="override")

    def to_toml(self) -> str:
        return _to_toml(self.model_dump())


def _validate(data: Mapping[str, Any], *, source: str) -> ServiceConfig:
    try:
        return ServiceConfig.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()
        )
        msg = f"invalid configuration ({source}): {problems}"
        raise ConfigError(msg) from None


def _env_overrides(environ: Mapping[str, str]) -> dict[str, dict[str, Any]]:
    sections = ServiceConfig.model_fields
    out: dict[str, dict[str, Any]] = {}
    for key, raw in environ.items():
        if not key.startswith(ENV_PREFIX) or "__" not in key:
            continue
        section, _, field = key[len(ENV_PREFIX) :].lower().partition("__")
        if section not in sections:
            msg = f"{key}: unknown config section {section!r}"
            raise ConfigError(msg)
        # JSON where it parses (numbers, booleans, lists, null), else the raw string.
        try:
            value: Any = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out.setdefault(section, {})[field] = value
    return out


def load_config(
    path: str | Path | None = None, *, environ: Mapping[str, str] | None = None
) -> ServiceConfig:
    """Defaults, then the TOML file (if given), then ``TRAVMAP_*`` variables."""
    data: dict[str, dict[str, Any]] = {}
    if path is not None:
        p = Path(path)
        try:
            with p.open("rb") as f:
                data = tomllib.load(f)
        except FileNotFoundError:
            msg = f"config file not found: {p}"
            raise ConfigError(msg) from None
        except tomllib.TOMLDecodeError as exc:
            msg = f"config file {p} is not valid TOML: {exc}"
            raise ConfigError(msg) from None
        except UnicodeDecodeError as exc:
            msg = f"config file {p} is not UTF-8 text (byte {exc.start}): TOML must be UTF-8"
            raise ConfigError(msg) from None
        except OSError as exc:  # a directory, no permission, ...
            msg = f"config file {p} cannot be read: {exc.strerror or exc}"
            raise ConfigError(msg) from None
    env = _env_overrides(os.environ if environ is None else environ)
    for section, values in env.items():
        data.setdefault(section, {}).update(values)
    return _validate(data, source=str(path) if path else "defaults")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    msg = f"cannot write {v!r} as TOML"
    raise TypeError(msg)


def _to_toml(data: Mapping[str, Mapping[str, Any]]) -> str:
    lines: list[str] = []
    for section, values in data.items():
        cls = ServiceConfig.model_fields[section].annotation
        fields = getattr(cls, "model_fields", {})
        lines.append(f"[{section}]")
        for key, value in values.items():
            desc = fields[key].description if key in fields else None
            if value is None:
                lines.append(f"# {key} = (unset)" + (f"  # {desc}" if desc else ""))
                continue
            line = f"{key} = {_toml_value(value)}"
            if desc:
                line += f"  # {desc}"
            lines.append(line)
        lines.append("")
    return "\n".join(lines)


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(
        "config",
        help="print or check the configuration",
        description=(
            "Print the effective configuration as TOML (defaults, then --config FILE, then "
            "TRAVMAP_<SECTION>__<FIELD> environment variables), or check a file."
        ),
    )
    p.add_argument("--print", action="store_true", dest="print_", help="print the configuration")
    p.add_argument("--config", metavar="FILE", help="a TOML file to load on top of the defaults")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"travmap config: {exc}", file=sys.stderr)
        return 2
    if args.print_ or not args.config:
        sys.stdout.write(cfg.to_toml())
    else:
        print(f"{args.config}: ok")
    return 0
