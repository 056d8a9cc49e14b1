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
import logging
import os
import sys
from typing import Any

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
            "sam3 package, GPU), sim (the simulator's segmenter; labels come from a running "
            "`python -m service.sim_node` over sim/labels, materials from --scene)."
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
            "llama.cpp server; backend sim: the VLM simulator's URL). The API key is read from "
            "the environment variable named by --api-key-env, on this host only."
        ),
    )
    rec.add_argument("--backend", required=True, choices=("openai", "sim"))
    rec.add_argument("--vlm-url", metavar="URL", help="base URL up to /v1 (default from config)")
    rec.add_argument("--vlm-model", metavar="NAME", help="model name (default from config)")
    rec.add_argument(
        "--api-key-env", metavar="VAR", help="environment variable with the key (config: "
        "vlm.api_key_env, default OPENAI_API_KEY)",
    )  # fmt: skip
    _common(rec)
    rec.set_defaults(func=main)
    return p


async def _run(args: argparse.Namespace, cfg: Any, stop: asyncio.Event) -> int:
    from service.bus import Bus
    from service.cli.serve import bus_config
    from service.keys import Keys
    from service.perception.worker import PerceptionWorker, RecognizeWorker, SegmentWorker

    keys = Keys(robot=cfg.bus.robot)
    name = args.name or f"{args.backend}-{os.getpid()}"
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
    from service.config import ConfigError, load_config
    from service.keys import validate_chunk

    prog = f"travmap worker {args.role}"
    try:
        cfg = apply_cli_overrides(load_config(args.config), args)
        if args.name:
            validate_chunk("--name", args.name)
    except (ConfigError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if args.max_in_flight is not None and args.max_in_flight < 1:
        print(f"{prog}: --max-in-flight must be >= 1", file=sys.stderr)
        return 2
    if args.role == "recognize" and args.backend == "sim" and not args.vlm_url:
        print(f"{prog}: --backend sim needs --vlm-url (the VLM simulator's URL)", file=sys.stderr)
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
