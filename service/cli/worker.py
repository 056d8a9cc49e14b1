"""``travmap worker segment|recognize``: one perception worker process.

A worker joins the Zenoh network (the options of ``travmap serve``, or the
``[bus]`` of a ``--config`` file such as ``deploy/cloud.toml``), serves its
backend on its own key and announces itself with a liveliness token carrying
its name, backend and capacity; the service's pool client spreads requests
over every live worker and fails over when one dies. Run as many as the
hardware allows, on the robot or on a GPU box behind a router.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import sys
import time
from typing import Any, cast

__all__ = ["add_parser", "main"]

log = logging.getLogger(__name__)


def _common(p: argparse.ArgumentParser) -> None:
    from service.cli.serve import add_common_bus_arguments

    p.add_argument(
        "--config", metavar="FILE", help="TOML config: its [bus] (and [vlm]) are used, e.g. "
        "deploy/cloud.toml",
    )  # fmt: skip
    p.add_argument(
        "--name",
        metavar="NAME",
        help="worker name, unique per role (one key chunk; default <backend>-<pid>)",
    )
    p.add_argument(
        "--max-in-flight",
        type=int,
        metavar="N",
        help="requests worked on at once; one more is answered 'busy' so the client goes "
        "elsewhere (segment default 2, recognize 4)",
    )
    p.add_argument(
        "--health-period", type=float, default=1.0, metavar="S", help="health/<name> period"
    )
    add_common_bus_arguments(p)


def _seconds_range(text: str) -> tuple[float, float]:
    from service.sim_node import seconds_range

    return seconds_range(text)


def scene_frames(scene_file: str | None) -> Any:
    """:class:`workers.sim.scene_frames.SceneFrames` of a scene, as `travmap sim record` renders."""
    from workers.sim.scene import load_scene
    from workers.sim.scene_frames import SceneFrames
    from workers.sim.simulator import Simulator

    scene = load_scene(scene_file)
    t0 = time.monotonic()
    frames = SceneFrames(Simulator(scene, lidar_rate_hz=None))
    log.info("%d frames of %s indexed in %.1f s", len(frames), scene.name, time.monotonic() - t0)
    return frames


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(
        "worker",
        help="run one perception worker (segmentation or VLM) for the service's pool",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    roles = p.add_subparsers(dest="role", metavar="ROLE", required=True)
    seg = roles.add_parser(
        "segment",
        help="serve a text-prompted segmenter (SAM3 or the simulator)",
        description=(
            "Serve segmentation on travmap/<robot>/perception/segment/<name>. Backends: sam3-onnx "
            "(samexporter ONNX graphs in --model DIR, CPU or CUDA), sam3-torch (the official "
            "sam3 package, GPU), sim (the simulator's segmenter, materials from --scene; labels "
            "from a running `python -m service.sim_node` over sim/labels, or with --labels-from "
            "scene rendered here from --scene and found by sight, for a replayed "
            "`travmap sim record` bag)."
        ),
    )
    seg.add_argument("--backend", required=True, choices=("sam3-onnx", "sam3-torch", "sim"))
    seg.add_argument("--model", metavar="DIR", help="SAM3 model folder (sam3-onnx, sam3-torch)")
    seg.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="execution device")
    seg.add_argument(
        "--vocab",
        metavar="PATH",
        help="CLIP vocabulary (bpe_simple_vocab_16e6.txt.gz, tokenizer.json, or vocab.json with "
        "merges.txt; a file or a folder) for the SAM3 backends; default: the --model folder, "
        "an installed sam3/open_clip/clip/samexporter package, then travmap's own copy",
    )
    sim = seg.add_argument_group("sim backend")
    sim.add_argument("--scene", metavar="FILE", help="scene file (default the paper arena)")
    sim.add_argument(
        "--sim-latency", type=float, default=0.15, metavar="S", help="answer time, s (0.15)"
    )
    sim.add_argument("--sim-boundary-px", type=int, default=2, metavar="PX", help="mask edge noise")
    sim.add_argument("--seed", type=int, default=None, help="noise seed")
    sim.add_argument(
        "--labels-from",
        choices=("sim-node", "scene"),
        default="sim-node",
        help="each frame's labels: sim-node asks a running `python -m service.sim_node` "
        "(sim/labels, by stamp; default); scene renders --scene's path here and recognises "
        "the frame by sight (any playback of a `travmap sim record` bag of that scene)",
    )
    test = seg.add_argument_group("testing")
    test.add_argument(
        "--fault",
        choices=("wrong-size", "few-masks", "confidence", "wrong-id"),
        help="reply wrongly on purpose (to test the client's seam checks)",
    )
    _common(seg)
    seg.set_defaults(func=main)
    rec = roles.add_parser(
        "recognize",
        help="serve material recognition through a VLM (holds the API key and the link)",
        description=(
            "Serve material recognition on travmap/<robot>/perception/recognize/<name>, asking "
            "an OpenAI-compatible Chat Completions endpoint (OpenAI, vLLM, Ollama /v1, the "
            "llama.cpp server). Backend sim: the VLM simulator, at --vlm-url if given (e.g. the "
            "one `python -m service.sim_node` serves), else started in this process on loopback "
            "over --scene's path, its frames found by sight (for a replayed `travmap sim record` "
            "bag; no real VLM needed). The API key is read from the environment variable named "
            "by --api-key-env, on this host only."
        ),
    )
    rec.add_argument("--backend", required=True, choices=("openai", "sim"))
    rec.add_argument(
        "--vlm-url",
        metavar="URL",
        help="base URL up to /v1 (openai: default from config; sim: default a simulator here)",
    )
    rec.add_argument("--vlm-model", metavar="NAME", help="model name (default from config)")
    rec.add_argument(
        "--api-key-env", metavar="VAR", help="environment variable with the key (config: "
        "vlm.api_key_env, default OPENAI_API_KEY)",
    )  # fmt: skip
    vsim = rec.add_argument_group("sim backend without --vlm-url")
    vsim.add_argument("--scene", metavar="FILE", help="scene file (default the paper arena)")
    vsim.add_argument(
        "--sim-latency",
        type=_seconds_range,
        default=(3.0, 6.0),
        metavar="LOW,HIGH",
        help="answer time, s (default 3,6: the paper's)",
    )
    vsim.add_argument("--seed", type=int, default=0, help="noise seed of names and mu")
    _common(rec)
    rec.set_defaults(func=main)
    return p


async def _run(args: argparse.Namespace, cfg: Any, stop: asyncio.Event) -> int:
    from service.runtime.keys import Keys

    keys = Keys(robot=cfg.bus.robot)
    name = args.name or f"{args.backend}-{os.getpid()}"
    frames: Any = None
    sim_vlm: Any = None
    own_vlm = args.role == "recognize" and args.backend == "sim" and not args.vlm_url
    with contextlib.ExitStack() as stack:
        if own_vlm or (
            args.role == "segment" and args.backend == "sim" and args.labels_from == "scene"
        ):
            # Before the token goes out: no request comes before the frames are known.
            frames = await asyncio.to_thread(scene_frames, args.scene)
        if own_vlm:
            from service.sim_node import material_table
            from workers.sim.scene import load_scene
            from workers.sim.vlm_server import VLMSimServer

            sim_vlm = stack.enter_context(
                VLMSimServer(
                    frames,
                    material_table(load_scene(args.scene)),
                    latency_s=args.sim_latency,
                    seed=args.seed,
                )
            )
            log.info("VLM simulator at %s", sim_vlm.url)
        return await _serve(args, cfg, stop, keys, name, frames=frames, sim_vlm=sim_vlm)


async def _serve(
    args: argparse.Namespace, cfg: Any, stop: asyncio.Event, keys: Any, name: str, *,
    frames: Any, sim_vlm: Any,
) -> int:  # fmt: skip
    from service.cli.serve import bus_config
    from service.perception.worker import PerceptionWorker, RecognizeWorker, SegmentWorker
    from service.runtime.bus import Bus

    async with Bus.open(bus_config(cfg)) as bus:
        worker: PerceptionWorker
        closer: Any
        if args.role == "segment":
            from service.perception.backends import make_segmenter

            sim_kw: dict[str, Any] = {}
            table = None
            if args.backend == "sim":
                from service.sim_node import material_table
                from workers.sim.scene import load_scene

                table = material_table(load_scene(args.scene))
                sim_kw = {
                    "latency_s": args.sim_latency,
                    "boundary_px": args.sim_boundary_px,
                    "seed": args.seed,
                }
            if args.backend == "sim" and args.labels_from == "scene":
                from workers.perception import backends as perception_backends
                from workers.perception.backends import SimOptions
                from workers.sim.segmenter import registry_label_source

                seg = perception_backends.make_segmenter(
                    "sim", label_source=registry_label_source(frames), table=table,
                    sim_options=cast("SimOptions", sim_kw),
                )  # fmt: skip
            else:
                seg = make_segmenter(
                    args.backend, bus=bus, keys=keys, table=table, model=args.model,
                    device=args.device, vocab=args.vocab, **sim_kw,
                )  # fmt: skip
            closer = seg
            worker = SegmentWorker(
                bus, keys, seg, name=name, backend=args.backend,
                max_in_flight=args.max_in_flight or 2, health_period_s=args.health_period,
                fault=args.fault,
            )  # fmt: skip
        else:
            from service.cli.serve import vlm_client

            # The same client, key policy and adaptive timeout as `travmap serve` uses.
            if args.api_key_env:
                cfg = cfg.replace(vlm={"api_key_env": args.api_key_env})
            if sim_vlm is not None:
                cfg = cfg.replace(vlm={"base_url": sim_vlm.url})
            vlm = vlm_client(cfg)
            closer = vlm

            def stats() -> dict[str, int]:
                s = vlm.stats()
                return {"requests": s.requests, "retries": s.retries, "failures": s.failures}

            worker = RecognizeWorker(
                bus, keys, vlm, name=name, backend=args.backend,
                max_in_flight=args.max_in_flight or 4, health_period_s=args.health_period,
                stats=stats,
            )  # fmt: skip
        worker.start()
        print(
            f"travmap worker: {args.role} worker {name} ({args.backend}, "
            f"{worker.max_in_flight} in flight) ready on {worker.key}",
            file=sys.stderr,
            flush=True,
        )
        try:
            await stop.wait()
        finally:
            await worker.aclose()
            await closer.aclose()
    return 0


def main(args: argparse.Namespace) -> int:
    from service.cli.serve import apply_cli_overrides, install_stop_signals
    from service.runtime.config import ConfigError, load_config
    from service.runtime.keys import validate_chunk

    prog = f"travmap worker {args.role}"
    try:
        cfg = apply_cli_overrides(load_config(args.config), args)
        if args.name:
            validate_chunk("--name", args.name)
    except (ConfigError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if args.backend == "sim" and args.scene:
        from workers.sim.scene import load_scene

        try:
            load_scene(args.scene)
        except (OSError, ValueError) as exc:
            print(f"{prog}: --scene: {exc}", file=sys.stderr)
            return 2
    if args.role == "segment" and args.labels_from == "scene" and args.backend != "sim":
        print(f"{prog}: --labels-from scene is for --backend sim only", file=sys.stderr)
        return 2
    if args.max_in_flight is not None and args.max_in_flight < 1:
        print(f"{prog}: --max-in-flight must be >= 1", file=sys.stderr)
        return 2

    async def run() -> int:
        stop = asyncio.Event()
        install_stop_signals(stop)
        return await _run(args, cfg, stop)

    from workers.perception.errors import SegmenterError

    try:
        return asyncio.run(run())
    except (ValueError, SegmenterError) as exc:
        # A backend that cannot start (model folder missing or broken, no CUDA, no sam3
        # package) or an insecure key: say why, exit 2.
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
