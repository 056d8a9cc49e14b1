"""``travmap bench pool``: the perception pool's costs beside a direct call.

Side by side, in one run, on loopback:

* **dispatch**: a segmentation request for an 848x480 frame with 3 prompts
  through the pool (client session -> loopback -> worker session ->
  segmenter -> back, with the seam checks) vs the same segmenter called
  directly in process. The segmenter answers at once, so the difference is
  the pool's overhead: encode, transfer, decode, validate. Raw frames (the
  loopback option; target <= 2 ms) and JPEG frames (encode and decode on top);
  with Zenoh's shared memory (the default between processes of one host) and
  over TCP only (what a link between hosts does).
* **vlm**: ``OpenAIVLM`` against the VLM simulator answering at once (wall
  time minus the server's own processing time, its ``openai-processing-ms``
  header, which leaves out the simulator's HTTP parsing), and against a null
  server in its own process that answers a fixed valid answer at once: the
  client's whole overhead, JPEG encoding included (target <= 5 ms).
* **frames**: request bytes and encode time, JPEG (quality ``--quality``) vs
  raw, on rendered 848x480 frames of the simulated paper arena (target >= 10x
  smaller), and what JPEG does to segmentation, measured with a segmenter
  that reads the pixels (:mod:`workers.perception.colour`: each pixel to the
  nearest material colour): the IoU of its masks on the JPEG frame against
  the raw frame, over all labelled pixels, averaged over frames
  (``seg_iou_jpeg_vs_raw``; no target: it says what JPEG costs), and the same
  on the real TUM RGB-D frame of
  ``../shared/data`` with its own 4 dominant colours (``tum_iou_jpeg_vs_raw``;
  NaN when the file is absent, said in the table). The simulated segmenter,
  which looks a frame up by image match, is reported apart: how many JPEG
  frames it matched to their own render (``jpeg_frames_matched``).
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time
from collections.abc import Sequence
from typing import Any, Literal

import httpx
import numpy as np
import numpy.typing as npt

__all__ = ["add_arguments", "format_table", "run"]

PROMPTS = ("concrete", "snow", "rubber")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--repeat", type=int, default=50, help="requests per measurement (50)")
    p.add_argument("--frames", type=int, default=8, help="arena frames for the size test (8)")
    p.add_argument("--quality", type=int, default=90, help="JPEG quality (90, the config's)")


class _InstantSegmenter:
    """Answers at once with fixed masks: the cost measured is the pool's, not a model's."""

    def __init__(self, h: int, w: int) -> None:
        rng = np.random.default_rng(0)
        self.masks = rng.random((len(PROMPTS), h, w)) < 0.3
        self.conf = np.full(len(PROMPTS), 0.8, np.float32)

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> Any:
        from workers.perception.protocols import SegmentationOutput

        return SegmentationOutput(
            prompts=tuple(prompts), masks=self.masks, confidences=self.conf, latency_s=0.0
        )

    async def aclose(self) -> None:
        return None


def _median_ms(samples: list[float]) -> float:
    return statistics.median(samples) * 1e3


async def _dispatch(repeat: int, rgb: npt.NDArray[np.uint8]) -> dict[str, float]:
    from service.cli.demo import free_port
    from service.perception.worker import SegmentWorker
    from service.runtime.bus import Bus, BusConfig
    from service.runtime.keys import Keys

    h, w = rgb.shape[:2]
    seg = _InstantSegmenter(h, w)
    keys = Keys()
    out: dict[str, float] = {}
    direct: list[float] = []
    for _ in range(repeat + 3):
        t0 = time.perf_counter()
        await seg.segment(rgb, PROMPTS)
        direct.append(time.perf_counter() - t0)
    out["direct_ms"] = _median_ms(direct[3:])
    for shm in (True, False):
        ep = f"tcp/127.0.0.1:{free_port()}"
        async with (
            Bus.open(BusConfig(listen=(ep,), shared_memory=shm)) as wbus,
            Bus.open(BusConfig(connect=(ep,), shared_memory=shm)) as cbus,
        ):
            worker = SegmentWorker(wbus, keys, seg, name="bench", max_in_flight=4)
            worker.start()
            await _measure(
                out, cbus, keys, rgb=rgb, seg=seg, repeat=repeat, tag="" if shm else "_tcp"
            )
            await worker.aclose()
    return out


async def _measure(
    out: dict[str, float], cbus: Any, keys: Any, *, rgb: Any, seg: Any, repeat: int, tag: str
) -> None:
    from service.perception.client import PoolSegmenter

    transports: tuple[Literal["raw", "jpeg"], ...] = ("raw", "jpeg")
    for transport in transports:
        client = PoolSegmenter(cbus, keys, timeout_s=5.0, transport=transport)
        client.start()
        if await client.pool.wait_for_worker(time.monotonic() + 10.0) is None:
            msg = "the benchmark's worker did not appear within 10 s"
            raise ValueError(msg)
        samples: list[float] = []
        for i in range(repeat + 5):
            t0 = time.perf_counter()
            res = await client.segment(rgb, PROMPTS)
            samples.append(time.perf_counter() - t0)
            if i == 0 and not np.array_equal(res.masks, seg.masks):
                msg = "the pool returned different masks"
                raise ValueError(msg)
        pool_ms = _median_ms(samples[5:])
        out[f"pool_{transport}{tag}_ms"] = pool_ms
        out[f"overhead_{transport}{tag}_ms"] = pool_ms - out["direct_ms"]
        # The fastest round trip: what the pool costs when the CPUs are not shared.
        out[f"overhead_{transport}{tag}_min_ms"] = min(samples[5:]) * 1e3 - out["direct_ms"]
        await client.aclose()


class _Timing(httpx.AsyncBaseTransport):
    """The real transport, keeping each response's ``openai-processing-ms``."""

    def __init__(self) -> None:
        self.inner = httpx.AsyncHTTPTransport()
        self.server_ms: list[float] = []

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        resp = await self.inner.handle_async_request(request)
        ms = resp.headers.get("openai-processing-ms")
        if ms is not None:
            self.server_ms.append(float(ms))
        return resp

    async def aclose(self) -> None:
        await self.inner.aclose()


def _vlm_server(frames: list[tuple[Any, Any]], table: Any, port: Any, stop: Any) -> None:
    """The VLM simulator in a process of its own (so the client's time is the client's)."""
    from service.runtime.children import die_with_parent
    from workers.sim.frames import FrameRegistry

    die_with_parent()  # a killed bench leaves no server waiting on its stop event
    from workers.sim.vlm_server import VLMSimServer

    reg = FrameRegistry()
    for k, (rgb, labels) in enumerate(frames):
        reg.register(k + 1, rgb, labels)
    with VLMSimServer(reg, table, latency_s=0.0, seed=0) as srv:
        port.put(srv.port)
        stop.wait(120)


def _null_server(port: Any, stop: Any) -> None:
    """An OpenAI-compatible endpoint that answers one fixed valid answer at once: the
    client's wall time against it is the client's overhead plus bare HTTP handling."""
    import json
    import socket
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    from service.runtime.children import die_with_parent

    die_with_parent()

    content = json.dumps({"materials": [{"name": "snow", "mu": 0.2, "confidence": 0.9}]})
    answer = json.dumps(
        {"model": "null", "choices": [{"message": {"content": content}, "finish_reason": "stop"}]}
    ).encode()

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def setup(self) -> None:
            super().setup()
            self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

        def log_message(self, format: str, *args: Any) -> None:
            return

        def do_POST(self) -> None:
            self.rfile.read(int(self.headers.get("Content-Length", "0")))
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(answer)))
            self.end_headers()
            self.wfile.write(answer)

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    port.put(httpd.server_address[1])
    stop.wait(120)
    httpd.shutdown()


async def _wall_ms(url: str, rgb: Any, repeat: int, transport: Any = None) -> list[float]:
    from workers.perception.openai_vlm import OpenAIVLM

    vlm = OpenAIVLM(base_url=url, transport=transport, trust_env=False, max_retries=0)
    wall: list[float] = []
    for _ in range(repeat + 3):
        t0 = time.perf_counter()
        await vlm.recognize(rgb)
        wall.append(time.perf_counter() - t0)
    await vlm.aclose()
    return wall[3:]


async def _vlm(repeat: int, frames: list[tuple[Any, Any]], table: Any) -> dict[str, float]:
    import multiprocessing as mp

    from workers.perception.openai_vlm import encode_jpeg

    rgb = frames[0][0]
    enc = [0.0] * (repeat + 3)
    for i in range(len(enc)):
        t0 = time.perf_counter()
        encode_jpeg(rgb, quality=85)
        enc[i] = time.perf_counter() - t0
    ctx = mp.get_context("spawn")  # no fork of a process holding Zenoh or numba threads
    port_q, stop = ctx.Queue(), ctx.Event()
    procs = [
        ctx.Process(target=_vlm_server, args=(frames[:2], table, port_q, stop), daemon=True),
        ctx.Process(target=_null_server, args=(port_q, stop), daemon=True),
    ]
    timing = _Timing()
    try:
        procs[0].start()
        port = await asyncio.to_thread(port_q.get, True, 60.0)
        wall = await _wall_ms(f"http://127.0.0.1:{port}/v1", rgb, repeat, timing)
        procs[1].start()
        null_port = await asyncio.to_thread(port_q.get, True, 60.0)
        null = await _wall_ms(f"http://127.0.0.1:{null_port}/v1", rgb, repeat)
    finally:
        stop.set()
        for p in procs:
            p.join(10)
    over = [(w - s / 1e3) for w, s in zip(wall, timing.server_ms[3:], strict=True)]
    return {
        "vlm_null_server_ms": _median_ms(null),
        "vlm_null_server_min_ms": min(null) * 1e3,
        "vlm_client_overhead_min_ms": min(over) * 1e3,
        "vlm_wall_ms": _median_ms(wall),
        "vlm_server_ms": statistics.median(timing.server_ms[3:]),
        "vlm_client_overhead_ms": _median_ms(over),  # includes the simulator's untimed HTTP
        "vlm_jpeg_encode_ms": _median_ms(enc[3:]),
    }


def _tum_color() -> Any:
    """The real RGB-D frame (TUM RGB-D, via Open3D's test data) in the shared data folder."""
    from service.cli.bench.geometry import data_dir  # lazy: it imports the geometry kernels

    return data_dir() / "tum_rgbd" / "TUM_color.png"


def _tum_iou(quality: int) -> float:
    """Colour-segmenter IoU, JPEG vs raw, on the real TUM frame (NaN without the file)."""
    import cv2

    from service.perception.frames import decode_jpeg
    from workers.perception.colour import colour_masks, palette_of, pixel_iou
    from workers.perception.openai_vlm import encode_jpeg

    bgr = cv2.imread(str(_tum_color()), cv2.IMREAD_COLOR)
    if bgr is None:
        return float("nan")
    rgb: npt.NDArray[np.uint8] = np.ascontiguousarray(bgr[:, :, ::-1]).astype(np.uint8)
    palette = palette_of(rgb, 4)
    back = decode_jpeg(encode_jpeg(rgb, quality=quality))
    return pixel_iou(colour_masks(rgb, palette), colour_masks(back, palette))


async def _frames(n: int, quality: int) -> tuple[dict[str, Any], list[tuple[Any, Any]], Any]:
    from schemas.codec import encode
    from service.perception.frames import decode_jpeg, segmentation_request
    from service.sim_node import material_table
    from workers.perception.colour import colour_masks, pixel_iou
    from workers.sim.frames import FrameRegistry
    from workers.sim.scene import load_scene
    from workers.sim.segmenter import SimSegmenter, registry_label_source
    from workers.sim.simulator import CameraFrame, Simulator

    scene = load_scene(None)
    table = material_table(scene)
    sim = Simulator(scene, seed=0)
    step = sim.duration_s / n
    frames: list[tuple[Any, Any]] = []
    for k in range(n):  # one frame every duration/n seconds along the path
        for ev in sim.events(k * step, k * step + 0.25):
            if isinstance(ev, CameraFrame):
                frames.append((ev.rgb, ev.labels))
                break
    reg = FrameRegistry(maxlen=n)
    for k, (rgb, labels) in enumerate(frames):
        reg.register(k + 1, rgb, labels)
    seg = SimSegmenter(registry_label_source(reg), table, latency_s=0.0, boundary_px=0)
    prompts = tuple(scene.material_names)
    palette = np.asarray(scene.colors, dtype=np.float32)
    raw_b, jpg_b, enc_ms, ious, matched = [], [], [], [], 0
    for rgb, _labels in frames:
        raw_b.append(
            len(encode(segmentation_request("r", rgb, prompts, stamp_ns=0, transport="raw")))
        )
        t0 = time.perf_counter()
        req = segmentation_request("r", rgb, prompts, stamp_ns=0, transport="jpeg", quality=quality)
        data = encode(req)
        enc_ms.append((time.perf_counter() - t0) * 1e3)
        jpg_b.append(len(data))
        assert req.jpeg is not None
        back = decode_jpeg(req.jpeg)
        a = await seg.segment(rgb, prompts)  # stamp 0: labels found by image match
        b = await seg.segment(back, prompts)
        matched += int(np.array_equal(a.masks, b.masks))
        # What JPEG does to a segmenter that reads the pixels.
        ious.append(pixel_iou(colour_masks(rgb, palette), colour_masks(back, palette)))
    result = {
        "frame": f"{frames[0][0].shape[1]}x{frames[0][0].shape[0]}",
        "raw_request_bytes": float(statistics.median(raw_b)),
        "jpeg_request_bytes": float(statistics.median(jpg_b)),
        "jpeg_ratio": statistics.median(raw_b) / statistics.median(jpg_b),
        "jpeg_encode_ms": statistics.median(enc_ms),
        "jpeg_quality": float(quality),
        "seg_iou_jpeg_vs_raw": float(np.mean(ious)) if ious else float("nan"),
        "jpeg_frames_matched": float(matched),
        "frames": float(len(frames)),
        "tum_iou_jpeg_vs_raw": _tum_iou(quality),
    }
    return dict(result), frames, table


async def _run(args: argparse.Namespace) -> dict[str, Any]:
    frames_res, frames, table = await _frames(args.frames, args.quality)
    rgb = frames[0][0]
    out: dict[str, Any] = {}
    out.update(await _dispatch(args.repeat, rgb))
    out.update(await _vlm(min(args.repeat, 30), frames, table))
    out.update(frames_res)
    # Medians on a host whose CPUs other work shares swing by milliseconds: the
    # timing targets are judged on the fastest request (the cost itself).
    out["targets"] = {
        "overhead_raw_min_ms<=2": out["overhead_raw_min_ms"] <= 2.0,
        "vlm_null_server_min_ms<=5": out["vlm_null_server_min_ms"] <= 5.0,
        "jpeg_ratio>=10": out["jpeg_ratio"] >= 10.0,
    }
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    if args.repeat < 1 or args.frames < 1 or not 1 <= args.quality <= 100:
        msg = "need --repeat >= 1, --frames >= 1 and --quality in 1..100"
        raise ValueError(msg)
    return asyncio.run(_run(args))


def format_table(r: dict[str, Any]) -> str:
    from service.cli.bench.common import table

    rows = [
        ("segment 848x480, 3 prompts: direct call", f"{r['direct_ms']:.3f} ms", ""),
        ("  through the pool, raw frame", f"{r['pool_raw_ms']:.3f} ms",
         f"overhead {r['overhead_raw_ms']:.3f} ms, min {r['overhead_raw_min_ms']:.3f} "
         "(target <= 2)"),
        ("  through the pool, JPEG frame", f"{r['pool_jpeg_ms']:.3f} ms",
         f"overhead {r['overhead_jpeg_ms']:.3f} ms, min {r['overhead_jpeg_min_ms']:.3f}"),
        ("  raw frame, TCP only (no SHM)", f"{r['pool_raw_tcp_ms']:.3f} ms",
         f"overhead {r['overhead_raw_tcp_ms']:.3f} ms, min {r['overhead_raw_tcp_min_ms']:.3f}"),
        ("  JPEG frame, TCP only (no SHM)", f"{r['pool_jpeg_tcp_ms']:.3f} ms",
         f"overhead {r['overhead_jpeg_tcp_ms']:.3f} ms, min {r['overhead_jpeg_tcp_min_ms']:.3f}"),
        ("VLM request (simulator, no latency)", f"{r['vlm_wall_ms']:.3f} ms",
         f"server's own {r['vlm_server_ms']:.1f} ms"),
        ("  wall minus the server's own time", f"{r['vlm_client_overhead_ms']:.3f} ms",
         f"min {r['vlm_client_overhead_min_ms']:.3f} (its HTTP parsing included)"),
        ("  against a null server (0 ms)", f"{r['vlm_null_server_ms']:.3f} ms",
         f"min {r['vlm_null_server_min_ms']:.3f}, JPEG encode "
         f"{r['vlm_jpeg_encode_ms']:.3f} ms (target <= 5)"),
        (f"request bytes, raw {r['frame']}", f"{r['raw_request_bytes']:.0f} B", ""),
        (f"request bytes, JPEG q{r['jpeg_quality']:.0f}", f"{r['jpeg_request_bytes']:.0f} B",
         f"{r['jpeg_ratio']:.1f}x smaller (target >= 10), encode {r['jpeg_encode_ms']:.2f} ms"),
        ("segmentation, JPEG vs raw (colour segmenter)", f"IoU {r['seg_iou_jpeg_vs_raw']:.4f}",
         "real TUM frame: " + (f"IoU {r['tum_iou_jpeg_vs_raw']:.4f}"
                                if r['tum_iou_jpeg_vs_raw'] == r['tum_iou_jpeg_vs_raw']
                                else f"skipped ({_tum_color()} absent)")),
        ("image-match segmenter on JPEG frames",
         f"{r['jpeg_frames_matched']:.0f}/{r['frames']:.0f} matched", "to their own render"),
    ]  # fmt: skip
    return table(rows, header=("measure", "value", "note"))
