"""``travmap bench sam3``: the sam3-onnx backend's own work per frame, model time excluded.

One 848x480 frame and 3 prompts, as the robot sends them. The decoder's
outputs have SAM3's real shapes (200 queries of 288x288 mask logits,
``--kept`` of them above the score threshold per prompt) and the image
encoder's input is SAM3's 1008x1008, so the work around the model is the
real work:

* pre-processing: the plain resize to 1008x1008 and the RGB planes
  (:func:`~workers.perception.sam3_onnx.preprocess_image`), and tokenising
  the prompts;
* post-processing, per prompt: scores, thresholds, the kept masks resized to
  the frame and unioned (:func:`~workers.perception.sam3_onnx.raw_to_material`).

Both are timed as functions beside the slow, obvious float64 references
(per-pixel bilinear resize, sigmoids everywhere), and once more inside the
real :class:`~workers.perception.sam3_onnx.Sam3OnnxSegmenter` running tiny
graphs of SAM3's format (its stage timers exclude the model calls, which
here are tiny stand-ins and say nothing of SAM3's own speed).
Target: pre + post <= 15 ms on one core. Wall-clock medians, and the
thread's CPU time beside them (on a shared machine the wall time also
counts the slices other processes held the core).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from service.cli.bench.common import median_ms, table

__all__ = ["TARGET_MS", "add_arguments", "format_table", "run"]

TARGET_MS = 15.0
"""Issue 8's target for pre- plus post-processing of one frame with 3 prompts."""
FRAME_HW = (480, 848)
PROMPTS = ("grass", "snow", "rock")
QUERIES = 200
MASK_SIDE = 288
IMAGE_SIDE = 1008


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeat", type=int, default=30, help="timed runs of ours (default 30)")
    parser.add_argument(
        "--reference-repeat", type=int, default=3, help="timed runs of the reference (default 3)"
    )
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs first (default 2)")
    parser.add_argument(
        "--kept",
        type=int,
        default=4,
        help="queries above the score threshold per prompt, of 200 (default 4)",
    )
    parser.add_argument(
        "--queries",
        type=int,
        default=QUERIES,
        help=f"decoder queries per prompt (default {QUERIES}: SAM3's)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="OpenCV and onnxruntime threads (default 1: one core)",
    )


def _decoder_tables(
    kept: int, queries: int = QUERIES, *, seed: int = 0
) -> tuple[npt.NDArray[np.float32], ...]:
    """Logits ``(1, Q)``, mask logits ``(1, Q, 288, 288)``, presence ``(1,)``: SAM3-like.

    Kept queries score sigmoid(2) * sigmoid(4) = 0.87; the others 0.02. Masks
    are smooth random fields (about half positive), like object masks.
    """
    import cv2

    rng = np.random.default_rng(seed)
    logits = np.full((1, queries), -4.0, np.float32)
    logits[0, :kept] = 2.0
    coarse = rng.normal(0.0, 4.0, (queries, 9, 9)).astype(np.float32)
    masks = np.stack(
        [cv2.resize(c, (MASK_SIDE, MASK_SIDE), interpolation=cv2.INTER_CUBIC) for c in coarse]
    )[None]
    return logits, masks.astype(np.float32), np.array([4.0], np.float32)


def _frame(seed: int = 1) -> npt.NDArray[np.uint8]:
    """An 848x480 RGB frame of smooth colour patches (a camera image, not noise)."""
    import cv2

    rng = np.random.default_rng(seed)
    h, w = FRAME_HW
    base = rng.integers(0, 256, (h // 8, w // 8, 3), dtype=np.uint8)
    return np.asarray(cv2.resize(base, (w, h), interpolation=cv2.INTER_LINEAR), dtype=np.uint8)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Time ours and the reference, then the real backend on tiny graphs; the JSON result."""
    if args.queries < 1 or not 0 <= args.kept <= args.queries:
        msg = f"--queries must be >= 1 and --kept in [0, queries], got {args.queries}, {args.kept}"
        raise ValueError(msg)
    if args.repeat < 1 or args.reference_repeat < 1 or args.threads < 1:
        msg = "--repeat, --reference-repeat and --threads must be >= 1"
        raise ValueError(msg)
    import importlib.util

    import cv2

    if importlib.util.find_spec("onnx") is None:
        msg = "the tiny SAM3 graphs need the onnx package (pip install 'travmap[dev]')"
        raise ValueError(msg)
    from workers.perception.sam3_onnx import (
        Sam3OnnxSegmenter,
        preprocess_image,
        preprocess_image_reference,
        raw_to_material,
        raw_to_material_reference,
    )
    from workers.perception.sam3_tiny import TinySam3, tiny_tokenizer, write_tiny_sam3

    cv2.setNumThreads(args.threads)
    rgb = _frame()
    logits, masks, presence = _decoder_tables(args.kept, args.queries)
    tok = tiny_tokenizer()
    size = (IMAGE_SIDE, IMAGE_SIDE)
    pred_logits, pred_masks, presence_dec = logits[..., None], masks, presence.reshape(1, 1)

    def pre() -> object:
        for p in PROMPTS:
            tok.tokenize(p)
        return preprocess_image(rgb, size)

    def pre_ref() -> object:
        for p in PROMPTS:
            tok.tokenize(p)
        return preprocess_image_reference(rgb, size)

    def post() -> list[tuple[npt.NDArray[np.bool_], float]]:
        return [raw_to_material(pred_logits, pred_masks, presence_dec, FRAME_HW) for _ in PROMPTS]

    def post_ref() -> list[tuple[npt.NDArray[np.bool_], float]]:
        return [
            raw_to_material_reference(pred_logits, pred_masks, presence_dec, FRAME_HW)
            for _ in PROMPTS
        ]

    pre_ms = median_ms(pre, repeat=args.repeat, warmup=args.warmup)
    post_ms = median_ms(post, repeat=args.repeat, warmup=args.warmup)
    pre_cpu_ms = median_ms(pre, repeat=args.repeat, warmup=args.warmup, clock=time.thread_time_ns)
    post_cpu_ms = median_ms(post, repeat=args.repeat, warmup=args.warmup, clock=time.thread_time_ns)
    pre_ref_ms = median_ms(pre_ref, repeat=args.reference_repeat, warmup=0)
    post_ref_ms = median_ms(post_ref, repeat=args.reference_repeat, warmup=0)
    fast_mask, fast_conf = post()[0]
    ref_mask, ref_conf = post_ref()[0]
    pre_diff = int(
        np.abs(
            preprocess_image(rgb, size).astype(np.int16)
            - preprocess_image_reference(rgb, size).astype(np.int16)
        ).max()
    )

    # The real backend, its stage timers around tiny graphs of SAM3's format.
    with tempfile.TemporaryDirectory(prefix="travmap-bench-sam3-") as tmp:
        spec = TinySam3(logits=logits, masks=masks, presence=presence, image_size=IMAGE_SIDE)
        seg = Sam3OnnxSegmenter(
            write_tiny_sam3(Path(tmp), spec), intra_op_threads=args.threads, tokenizer=tok
        )
        for _ in range(args.warmup):
            seg.segment_blocking(rgb, PROMPTS)
        stages: list[tuple[float, float, float, float, float]] = []
        for _ in range(args.repeat):
            out, t = seg.segment_blocking(rgb, PROMPTS)
            stages.append(
                (t.preprocess_s, t.postprocess_s, t.model_s, out.latency_s, t.processing_cpu_s)
            )
    med = np.median(np.array(stages) * 1e3, axis=0)

    total = pre_ms + post_ms
    total_ref = pre_ref_ms + post_ref_ms
    return {
        "frame": f"{FRAME_HW[1]}x{FRAME_HW[0]}",
        "prompts": len(PROMPTS),
        "queries": args.queries,
        "mask_side": MASK_SIDE,
        "image_side": IMAGE_SIDE,
        "kept_per_prompt": args.kept,
        "threads": args.threads,
        "pre_ms": round(pre_ms, 3),
        "post_ms": round(post_ms, 3),
        "total_ms": round(total, 3),
        "reference_pre_ms": round(pre_ref_ms, 3),
        "reference_post_ms": round(post_ref_ms, 3),
        "reference_total_ms": round(total_ref, 3),
        "speedup_vs_reference": round(total_ref / total, 1),
        "pre_cpu_ms": round(pre_cpu_ms, 3),
        "post_cpu_ms": round(post_cpu_ms, 3),
        "total_cpu_ms": round(pre_cpu_ms + post_cpu_ms, 3),
        "target_ms": TARGET_MS,
        "meets_target": bool(total <= TARGET_MS),
        "meets_target_cpu": bool(pre_cpu_ms + post_cpu_ms <= TARGET_MS),
        "backend_pre_ms": round(float(med[0]), 3),
        "backend_post_ms": round(float(med[1]), 3),
        "backend_total_ms": round(float(med[0] + med[1]), 3),
        "backend_total_cpu_ms": round(float(med[4]), 3),
        "backend_tiny_model_ms": round(float(med[2]), 3),
        "backend_call_ms": round(float(med[3]), 3),
        "masks_agree_with_reference": bool((fast_mask == ref_mask).mean() > 0.9999),
        "mask_pixels_differing": int((fast_mask != ref_mask).sum()),
        "confidence_agrees": bool(abs(fast_conf - ref_conf) < 1e-6),
        "preprocess_max_abs_diff": pre_diff,
    }


def format_table(r: dict[str, Any]) -> str:
    """The side-by-side table ``main`` prints above the JSON line."""

    def ms(v: float) -> str:
        return f"{v:.3f}"

    rows = [
        (
            "pre: resize to 1008x1008 + planes + tokens",
            ms(r["pre_ms"]),
            ms(r["pre_cpu_ms"]),
            ms(r["reference_pre_ms"]),
            f"{r['reference_pre_ms'] / r['pre_ms']:.1f}x",
        ),
        (
            f"post: {r['prompts']} prompts x {r['kept_per_prompt']} kept of {r['queries']}",
            ms(r["post_ms"]),
            ms(r["post_cpu_ms"]),
            ms(r["reference_post_ms"]),
            f"{r['reference_post_ms'] / r['post_ms']:.1f}x" if r["post_ms"] > 0 else "n/a",
        ),
        (
            "pre + post",
            ms(r["total_ms"]),
            ms(r["total_cpu_ms"]),
            ms(r["reference_total_ms"]),
            f"{r['speedup_vs_reference']:.1f}x",
        ),
    ]
    verdict = "meets" if r["meets_target"] else "MISSES"
    verdict_cpu = "meets" if r["meets_target_cpu"] else "misses"
    lines = [
        f"sam3-onnx pre/post-processing: {r['frame']} frame, {r['prompts']} prompts, "
        f"{r['queries']} queries of {r['mask_side']}x{r['mask_side']}, encoder input "
        f"{r['image_side']}x{r['image_side']}, {r['threads']} thread(s); model time excluded",
        "",
        table(rows, header=("stage", "ours ms", "ours cpu ms", "reference ms", "ratio")),
        "",
        f"pre + post {r['total_ms']:.3f} ms wall {verdict} the target of "
        f"{r['target_ms']:.0f} ms ({r['total_cpu_ms']:.3f} ms of CPU {verdict_cpu} it)",
        f"inside Sam3OnnxSegmenter on tiny SAM3-format graphs: pre {r['backend_pre_ms']:.3f} ms"
        f" + post {r['backend_post_ms']:.3f} ms = {r['backend_total_ms']:.3f} ms wall,"
        f" {r['backend_total_cpu_ms']:.3f} ms CPU"
        f" (tiny models {r['backend_tiny_model_ms']:.3f} ms, not SAM3's speed)",
        f"agreement: masks {r['mask_pixels_differing']} pixels differ, confidence "
        f"{'equal' if r['confidence_agrees'] else 'DIFFERS'}, pre-processing within "
        f"{r['preprocess_max_abs_diff']} grey level(s)",
    ]
    return "\n".join(lines)
