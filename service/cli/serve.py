"""``travmap serve``: the traversability service on a Zenoh network.

Start-up in order — config, bus session, VLM client, segmenter client,
orchestrator — and tear-down in reverse on SIGINT/SIGTERM, within about a
second. Every option can also come from the config file or
``TRAVMAP_<SECTION>__<FIELD>`` variables; the command line wins.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Any

from service.runtime.config import ConfigError, ServiceConfig, load_config

__all__ = ["add_parser", "apply_cli_overrides", "main", "run_service", "vlm_client"]

log = logging.getLogger(__name__)


def add_common_bus_arguments(p: argparse.ArgumentParser) -> None:
    """``--robot`` and the Zenoh options of :func:`service.runtime.bus.add_bus_arguments`."""
    from service.runtime.bus import add_bus_arguments

    p.add_argument("--robot", help="robot name: keys live under travmap/<robot>/ (default robot)")
    add_bus_arguments(p)


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(
        "serve",
        help="run the traversability service on a Zenoh network",
        description=(
            "Subscribe to LiDAR, camera and tf on travmap/<robot>/..., ask the VLM (an "
            "OpenAI-compatible endpoint) for materials off the critical path, segment frames "
            "through the perception/segment queryable, and publish map/traversability, "
            "map/slope, map/friction and map/confidence."
        ),
    )
    p.add_argument(
        "--config", metavar="FILE", help="TOML configuration (see `travmap config --print`)"
    )
    p.add_argument("--mode", choices=("improved", "paper"), help="pipeline (default improved)")
    p.add_argument(
        "--vlm-url", metavar="URL", help="OpenAI-compatible base URL, e.g. http://host:8000/v1"
    )
    p.add_argument("--vlm-model", metavar="NAME", help="model name (default gpt-4.1-mini)")
    p.add_argument(
        "--vlm-via",
        choices=("http", "bus"),
        help="http: call --vlm-url from here; bus: ask `travmap worker recognize` workers",
    )
    p.add_argument(
        "--seg-transport",
        choices=("jpeg", "raw"),
        help="frames to the segmentation workers as JPEG (uplink) or raw (loopback)",
    )
    add_common_bus_arguments(p)
    from service.ros2.cli import add_record_argument, add_ros2_arguments

    add_ros2_arguments(p)
    add_record_argument(p)
    p.set_defaults(func=main)
    return p


def apply_cli_overrides(cfg: ServiceConfig, args: argparse.Namespace) -> ServiceConfig:
    bus: dict[str, Any] = {}
    if getattr(args, "robot", None):
        bus["robot"] = args.robot
    if getattr(args, "zenoh_listen", None):
        bus["listen"] = tuple(args.zenoh_listen)
    if getattr(args, "zenoh_connect", None):
        bus["connect"] = tuple(args.zenoh_connect)
    if getattr(args, "zenoh_mode", None):
        bus["mode"] = args.zenoh_mode
    if getattr(args, "zenoh_scouting", False):
        bus["multicast_scouting"] = True
    for opt in ("tls_ca", "tls_cert", "tls_key"):
        if getattr(args, f"zenoh_{opt}", None):
            bus["tls_root_ca" if opt == "tls_ca" else opt] = getattr(args, f"zenoh_{opt}")
    if getattr(args, "ros2", False) and not (bus.get("connect") or cfg.bus.connect):
        # rmw_zenoh's nodes meet at their router; relayed by it, we reach them as a client.
        from service.ros2.cli import RMW_ZENOH_ROUTER

        bus.setdefault("mode", "client")
        bus["connect"] = (RMW_ZENOH_ROUTER,)
    vlm: dict[str, Any] = {}
    if getattr(args, "vlm_url", None):
        vlm["base_url"] = args.vlm_url
    if getattr(args, "vlm_model", None):
        vlm["model"] = args.vlm_model
    if getattr(args, "vlm_via", None):
        vlm["via"] = args.vlm_via
    seg: dict[str, Any] = {}
    if getattr(args, "seg_transport", None):
        seg["transport"] = args.seg_transport
    service: dict[str, Any] = {}
    if getattr(args, "mode", None):
        service["mode"] = args.mode
    return cfg.replace(bus=bus, vlm=vlm, service=service, segmenter=seg)


def bus_config(cfg: ServiceConfig) -> Any:
    from service.runtime.bus import BusConfig

    b = cfg.bus
    return BusConfig(
        mode=b.mode,
        listen=tuple(b.listen),
        connect=tuple(b.connect),
        multicast_scouting=b.multicast_scouting,
        tls_root_ca=b.tls_root_ca,
        tls_cert=b.tls_cert,
        tls_key=b.tls_key,
    )


def read_api_key_file(path: str) -> str:
    """The key in ``path`` (surrounding whitespace stripped); ValueError naming the file,
    never its content, when it cannot be read or is empty."""
    try:
        key = Path(path).read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        msg = f"vlm.api_key_file {path!r} cannot be read: {getattr(exc, 'strerror', None) or exc}"
        raise ValueError(msg) from None
    if not key:
        msg = f"vlm.api_key_file {path!r} is empty"
        raise ValueError(msg)
    return key


def vlm_client(cfg: ServiceConfig) -> Any:
    """The OpenAI-compatible VLM client as configured (``[vlm]``).

    The key comes only from ``vlm.api_key_file`` or else the variable
    ``vlm.api_key_env`` names (unset: no key, never ``OPENAI_API_KEY``
    instead); it is redacted from every log line; a key over plain http to a
    non-loopback host raises ``ValueError`` unless ``vlm.allow_insecure_key``.
    The timeout adapts to the endpoint's latency within
    ``[vlm.timeout_min_s, vlm.timeout_max_s]``.
    """
    from workers.perception.openai_vlm import OpenAIVLM

    v = cfg.vlm
    return OpenAIVLM(
        base_url=v.base_url,
        model=v.model,
        api_key=read_api_key_file(v.api_key_file) if v.api_key_file else None,
        api_key_env=v.api_key_env,
        allow_insecure_key=v.allow_insecure_key,
        timeout_s=v.timeout_s,
        timeout_min_s=min(v.timeout_min_s, v.timeout_s),
        timeout_max_s=v.timeout_max_s,
        timeout_factor=v.timeout_factor,
        timeout_window=v.timeout_window,
        max_retries=v.max_retries,
        mu_max=cfg.friction.mu_max,
    )


async def run_service(
    cfg: ServiceConfig,
    stop: asyncio.Event,
    *,
    ros2: Any = None,
    record: Path | None = None,
) -> dict[str, int]:
    """Run until ``stop`` is set; returns the orchestrator's counters.

    ros2: :class:`service.ros2.bridge.Ros2Options` to run the ROS 2 bridge
    beside the service on the same bus; record: write the output grids there
    (:class:`service.ros2.record.GridRecorder`).
    """
    from service.friction_cache import cache_from_config
    from service.perception.client import PoolRecognizer, PoolSegmenter
    from service.pipelines import Orchestrator
    from service.runtime.bus import Bus
    from service.runtime.keys import Keys
    from workers.perception.protocols import MaterialRecognizer

    keys = Keys(robot=cfg.bus.robot)
    # A corrupt file is set aside with a warning; the configuration's rules apply.
    cache = await asyncio.to_thread(cache_from_config, cfg, now_s=time.time())
    async with Bus.open(bus_config(cfg)) as bus:
        vlm: MaterialRecognizer
        pool_vlm: PoolRecognizer | None = None
        if cfg.vlm.via == "bus":
            # The recognize workers hold the VLM link and its key; the robot holds neither.
            pool_vlm = PoolRecognizer(
                bus, keys, timeout_s=cfg.vlm.timeout_s * (cfg.vlm.max_retries + 1),
                mu_max=cfg.friction.mu_max,
            )  # fmt: skip
            pool_vlm.start()
            vlm = pool_vlm
        else:
            vlm = vlm_client(cfg)
        seg = PoolSegmenter(
            bus, keys, timeout_s=cfg.segmenter.timeout_s, transport=cfg.segmenter.transport,
            jpeg_quality=cfg.segmenter.jpeg_quality,
        )  # fmt: skip
        seg.start()  # health/<node> shows its workers, requests per worker and friction_stale
        # Beside the service, on its bus: they only subscribe to map/* and publish sensors.
        extras: list[asyncio.Task[None]] = []
        bridge = None
        if ros2 is not None:
            from service.ros2.bridge import Ros2Bridge

            bridge = Ros2Bridge(bus, keys, ros2)
            extras.append(asyncio.create_task(bridge.run(stop), name="ros2-bridge"))
        if record is not None:
            from service.ros2.record import GridRecorder

            recorder = GridRecorder(record, topic=ros2.topic if ros2 else "/traversability")
            recorder.open()
            extras.append(asyncio.create_task(recorder.run(bus, keys, stop), name="record"))
        try:
            orch = Orchestrator(cfg, bus, keys, vlm, seg, cache=cache)
            await orch.run(stop)
            stats = dict(orch.stats)
            if bridge is not None:
                stats.update({f"ros2_{k}": v for k, v in bridge.counters().items()})
            return stats
        finally:
            stop.set()
            await asyncio.gather(*extras, return_exceptions=True)
            await seg.aclose()
            await vlm.aclose()


def install_stop_signals(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)


def main(args: argparse.Namespace) -> int:
    from service.ros2.cli import ros2_options
    from service.ros2.errors import Ros2Error

    try:
        cfg = apply_cli_overrides(load_config(args.config), args)
        ros2 = ros2_options(args)
    except (ConfigError, ValueError) as exc:
        print(f"travmap serve: {exc}", file=sys.stderr)
        return 2
    record = getattr(args, "record", None)
    if record is not None and (record.suffix != ".mcap" or record.exists()):
        why = "must end in .mcap" if record.suffix != ".mcap" else "exists already"
        print(f"travmap serve: --record {record} {why}", file=sys.stderr)
        return 2

    async def _run() -> dict[str, int]:
        stop = asyncio.Event()
        install_stop_signals(stop)
        return await run_service(cfg, stop, ros2=ros2, record=record)

    from service.pipelines import OrchestratorError
    from service.runtime.bus import BusError
    from workers.perception.openai_vlm import InsecureKeyError

    try:
        stats = asyncio.run(_run())
    except InsecureKeyError as exc:
        print(f"travmap serve: {exc}", file=sys.stderr)
        return 2
    except BusError as exc:
        hint = ""
        if ros2 is not None:
            hint = " (is rmw_zenoh's router running? ros2 run rmw_zenoh_cpp rmw_zenohd)"
        print(f"travmap serve: {exc}{hint}", file=sys.stderr)
        return 1
    except (OrchestratorError, Ros2Error) as exc:
        print(f"travmap serve: {exc}", file=sys.stderr)
        return 1
    log.info("stopped: %s", stats)
    return 0
