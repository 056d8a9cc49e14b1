"""SAM3 on onnxruntime, in samexporter 0.5.0's export format (INTEROP.md, "SAM3 on onnxruntime").

A model folder holds three graphs (weights in ``.onnx.data`` beside each):

* ``sam3_image_encoder.onnx``: ``image`` uint8 ``[3, 1008, 1008]`` RGB, a
  plain resize of the frame (normalisation is inside the graph) ->
  ``vision_pos_enc_{0,1,2}``, ``backbone_fpn_{0,1,2}``. Runs once per frame.
* ``sam3_language_encoder.onnx``: ``tokens`` int64 ``[1, 32]`` (CLIP BPE,
  :mod:`.clip_tokenizer`) -> ``text_attention_mask``, ``text_memory``,
  ``text_embeds``. Runs once per distinct prompt; the result is cached by
  token ids, so a material named every frame is encoded once.
* ``sam3_decoder.onnx``: the image features, the text features as
  ``language_mask``/``language_features``/``language_embeds``, an empty box
  prompt (``box_masks`` all True: text only) and the frame size -> raw
  ``pred_logits [1,Q,1]``, ``pred_masks [1,Q,288,288]`` (logits),
  ``presence_logit_dec [1,1]``, ``pred_boxes``. Runs once per prompt. Only the
  inputs that the graph lists are fed (onnxsim drops unused ones).

Post-processing per prompt (:func:`raw_to_material`), as the official
``Sam3Processor``: ``score = sigmoid(logit) * sigmoid(presence)``, queries
with ``score > score_threshold`` kept, their masks resized bilinearly
(half-pixel centres) to the frame and thresholded at ``sigmoid > 0.5``; the
material's mask is the union of its kept masks and its confidence their
highest score.

Older exports (samexporter <= 0.4, wkentaro/sam3-onnx) whose decoder outputs
thresholded ``boxes``/``scores``/``masks`` are recognised by those output
names (:func:`decoder_format`) and post-processed by
:func:`thresholded_to_material` (probabilities at the mask grid, as
wkentaro's 288x288, are resized bilinearly before the 0.5 threshold).

The image features stay on the execution provider's device between the
encoder and the per-prompt decoder runs (ONNX Runtime I/O binding), so on
CUDA the ~100 MB of features are not copied to the host and back per prompt.

:class:`Sam3OnnxSegmenter` is the :class:`~workers.perception.protocols.Segmenter`;
the model runs in a worker thread (``asyncio.to_thread``), so the event loop
stays free. Pre- and post-processing are module functions, with slow
float64 references beside them (``*_reference``) for the tests and
``travmap bench sam3``.
"""

from __future__ import annotations

import asyncio
import math
import os
import threading
import time
from collections import OrderedDict, defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt

from workers.perception.clip_tokenizer import CONTEXT_LENGTH, ClipTokenizer, load_tokenizer
from workers.perception.errors import BackendUnavailableError, ModelFilesError, SegmenterError
from workers.perception.protocols import SegmentationOutput, check_prompts, check_rgb

__all__ = [
    "DECODER_FILE",
    "DEFAULT_IMAGE_SIZE",
    "IMAGE_ENCODER_FILE",
    "LANGUAGE_ENCODER_FILE",
    "MODEL_FILES",
    "DecoderFormat",
    "Sam3OnnxSegmenter",
    "Sam3Timings",
    "bilinear_resize_reference",
    "decoder_format",
    "parse_device",
    "preprocess_image",
    "preprocess_image_reference",
    "raw_to_material",
    "raw_to_material_reference",
    "thresholded_to_material",
]

IMAGE_ENCODER_FILE = "sam3_image_encoder.onnx"
LANGUAGE_ENCODER_FILE = "sam3_language_encoder.onnx"
DECODER_FILE = "sam3_decoder.onnx"
MODEL_FILES = (IMAGE_ENCODER_FILE, LANGUAGE_ENCODER_FILE, DECODER_FILE)
DEFAULT_IMAGE_SIZE = 1008
"""Image encoder input side, pixels, when the graph's input shape is symbolic."""

DecoderFormat = Literal["raw", "thresholded"]

VISION_NAMES = (
    "vision_pos_enc_0",
    "vision_pos_enc_1",
    "vision_pos_enc_2",
    "backbone_fpn_0",
    "backbone_fpn_1",
    "backbone_fpn_2",
)
# Language encoder output -> decoder input of the same tensor.
LANGUAGE_NAMES = {
    "text_attention_mask": "language_mask",
    "text_memory": "language_features",
    "text_embeds": "language_embeds",
}
PROMPT_NAMES = ("box_coords", "box_labels", "box_masks")
SIZE_NAMES = ("original_height", "original_width")
DECODER_INPUTS = frozenset((*VISION_NAMES, *LANGUAGE_NAMES.values(), *PROMPT_NAMES, *SIZE_NAMES))
RAW_OUTPUTS = ("pred_logits", "pred_masks")
PRESENCE_OUTPUT = "presence_logit_dec"
THRESHOLDED_OUTPUTS = ("boxes", "scores", "masks")

FloatArray = npt.NDArray[np.floating[Any]]
IndexArray = npt.NDArray[np.intp]


# --- pure pre- and post-processing --------------------------------------------------------


def preprocess_image(rgb: npt.NDArray[np.uint8], size_hw: tuple[int, int]) -> npt.NDArray[np.uint8]:
    """The image encoder's input: ``(3, h, w)`` uint8 RGB, a plain bilinear resize of ``rgb``.

    No letterbox: SAM3 stretches the frame to its square input, and its masks
    come back in that stretched frame, which :func:`raw_to_material` undoes.

    Args:
        rgb: ``(H, W, 3)`` uint8 RGB frame.
        size_hw: the encoder's input ``(h, w)``, pixels (SAM3: 1008 x 1008).
    """
    h, w = size_hw
    out = np.empty((3, h, w), dtype=np.uint8)
    # Split the small frame, then resize each plane straight into its slot of
    # the output: no interleaved 1008x1008x3 copy to transpose (measured 1.6
    # ms against 2.0-3.0 ms for resize-then-transpose, one core).
    for c, plane in enumerate(cv2.split(rgb)):
        cv2.resize(plane, (w, h), dst=out[c], interpolation=cv2.INTER_LINEAR)
    return out


def bilinear_resize_reference(
    img: npt.NDArray[Any], size_hw: tuple[int, int]
) -> npt.NDArray[np.float64]:
    """Slow, obvious bilinear resize of ``(h, w[, c])``, float64, half-pixel centres.

    The formula of ``torch.nn.functional.interpolate(mode="bilinear",
    align_corners=False)`` and OpenCV's ``INTER_LINEAR``: output pixel ``x``
    samples the input at ``(x + 0.5) * in / out - 0.5``, clamped to the edge.
    """
    src = np.asarray(img, dtype=np.float64)
    out_h, out_w = size_hw
    in_h, in_w = src.shape[:2]

    def taps(n_out: int, n_in: int) -> tuple[IndexArray, IndexArray, FloatArray]:
        pos = (np.arange(n_out, dtype=np.float64) + 0.5) * (n_in / n_out) - 0.5
        pos = np.clip(pos, 0.0, n_in - 1)
        lo = np.floor(pos).astype(np.intp)
        hi = np.minimum(lo + 1, n_in - 1)
        return lo, hi, pos - lo

    y0, y1, fy = taps(out_h, in_h)
    x0, x1, fx = taps(out_w, in_w)
    extra = (None,) * (src.ndim - 2)
    fy2 = fy[(slice(None), None, *extra)]
    fx2 = fx[(None, slice(None), *extra)]
    top = src[y0][:, x0] * (1.0 - fx2) + src[y0][:, x1] * fx2
    bottom = src[y1][:, x0] * (1.0 - fx2) + src[y1][:, x1] * fx2
    result: npt.NDArray[np.float64] = top * (1.0 - fy2) + bottom * fy2
    return result


def preprocess_image_reference(
    rgb: npt.NDArray[np.uint8], size_hw: tuple[int, int]
) -> npt.NDArray[np.uint8]:
    """:func:`preprocess_image` the slow way (float64 bilinear, rounded); within 1 of it."""
    resized = bilinear_resize_reference(rgb, size_hw)
    out = np.clip(np.rint(resized), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(out.transpose(2, 0, 1))


def _sigmoid(x: FloatArray) -> npt.NDArray[np.float64]:
    z = np.clip(np.asarray(x, dtype=np.float64), -80.0, 80.0)  # exp overflows past ~700
    out: npt.NDArray[np.float64] = 1.0 / (1.0 + np.exp(-z))
    return out


def _logit(p: float) -> float:
    """Inverse sigmoid: ``sigmoid(x) > p`` exactly when ``x > logit(p)``."""
    return math.log(p / (1.0 - p))


def _check_probability(name: str, p: float) -> None:
    if not (0.0 < p < 1.0):
        msg = f"{name} must be in (0, 1), got {p!r}"
        raise ValueError(msg)


def raw_to_material(
    pred_logits: FloatArray,
    pred_masks: FloatArray,
    presence_logit: FloatArray | None,
    frame_hw: tuple[int, int],
    *,
    score_threshold: float = 0.5,
    mask_threshold: float = 0.5,
) -> tuple[npt.NDArray[np.bool_], float]:
    """One material's mask and confidence from the raw decoder outputs.

    Args:
        pred_logits: ``[1, Q, 1]`` (or ``[Q]``) query logits.
        pred_masks: ``[1, Q, m, m]`` (or ``[Q, m, m]``) mask logits in the
            stretched model frame (SAM3: m = 288).
        presence_logit: ``presence_logit_dec`` (one value), or None when the
            export has no presence head (then it gates nothing).
        frame_hw: the frame's ``(H, W)``, pixels.
        score_threshold: keep queries with ``sigmoid(logit) * sigmoid(presence)``
            above it (SAM3: 0.5).
        mask_threshold: a pixel is in a mask when the sigmoid of its resized
            logit is above it (SAM3: 0.5).

    Returns:
        ``(H, W)`` bool, the union of the kept masks, and the highest kept
        score in ``[0, 1]`` (0.0 and an empty mask when no query is kept).

    Raises:
        ValueError: inconsistent shapes.
    """
    _check_probability("score_threshold", score_threshold)
    _check_probability("mask_threshold", mask_threshold)
    logits = np.asarray(pred_logits).reshape(-1)
    masks = np.asarray(pred_masks)
    if masks.ndim == 4:
        masks = masks[0]
    if masks.ndim != 3 or masks.shape[0] != logits.shape[0]:
        msg = (
            f"pred_masks {np.shape(pred_masks)} does not match pred_logits {np.shape(pred_logits)}"
        )
        raise ValueError(msg)
    presence = 1.0
    if presence_logit is not None:
        presence = float(_sigmoid(np.asarray(presence_logit).reshape(-1)[:1])[0])
    scores = _sigmoid(logits) * presence
    h, w = frame_hw
    union = np.zeros((h, w), dtype=np.bool_)
    keep = np.flatnonzero(scores > score_threshold)
    if keep.size == 0:
        return union, 0.0
    cut = _logit(mask_threshold)
    # One buffer pair for all kept masks: a fresh 1.6 MB array per mask cost
    # ~15 % of the post-processing in page faults (measured).
    above = np.empty((h, w), dtype=np.bool_)
    resized = np.empty((h, w), dtype=np.float32)
    for q in keep:
        m = np.asarray(masks[q], dtype=np.float32)
        # A bilinear sample is a convex mix of its taps: a mask with no logit
        # above the cut cannot have one after resizing, so skip its resize.
        if not float(m.max()) > cut:
            continue
        cv2.resize(m, (w, h), dst=resized, interpolation=cv2.INTER_LINEAR)
        np.greater(resized, cut, out=above)
        union |= above
    return union, float(scores[keep].max())


def raw_to_material_reference(
    pred_logits: FloatArray,
    pred_masks: FloatArray,
    presence_logit: FloatArray | None,
    frame_hw: tuple[int, int],
    *,
    score_threshold: float = 0.5,
    mask_threshold: float = 0.5,
) -> tuple[npt.NDArray[np.bool_], float]:
    """:func:`raw_to_material` the slow, obvious way: float64, every query, sigmoids."""
    logits = np.asarray(pred_logits, dtype=np.float64).reshape(-1)
    masks = np.asarray(pred_masks, dtype=np.float64)
    if masks.ndim == 4:
        masks = masks[0]
    presence = 1.0 if presence_logit is None else float(np.asarray(presence_logit).reshape(-1)[0])
    union = np.zeros(frame_hw, dtype=np.bool_)
    best = 0.0
    for q in range(logits.shape[0]):
        score = (1.0 / (1.0 + math.exp(-logits[q]))) * (
            1.0 if presence_logit is None else 1.0 / (1.0 + math.exp(-presence))
        )
        if score <= score_threshold:
            continue
        best = max(best, score)
        prob = 1.0 / (1.0 + np.exp(-bilinear_resize_reference(masks[q], frame_hw)))
        union |= prob > mask_threshold
    return union, best


def thresholded_to_material(
    scores: FloatArray,
    masks: npt.NDArray[Any],
    frame_hw: tuple[int, int],
    *,
    score_threshold: float = 0.5,
) -> tuple[npt.NDArray[np.bool_], float]:
    """One material from an older export's thresholded ``scores`` and ``masks``.

    Args:
        scores: ``(N,)`` (or ``(1, N)``) detection scores in ``[0, 1]``.
        masks: ``(N, 1, h, w)`` or ``(N, h, w)``: bool, integer (non-zero is
            in) or float probabilities (above 0.5 is in). Masks at another
            size than the frame are resized to it: probabilities bilinearly
            (half-pixel centres) *before* the 0.5 threshold, as SAM3's own
            post-processing resizes before it thresholds
            (sam3/model/sam3_image_processor.py ``_forward_grounding`` and
            sam3/eval/postprocessors.py ``_process_masks``: ``interpolate(...,
            mode="bilinear", align_corners=False).sigmoid() > 0.5``) and as
            wkentaro/sam3-onnx's runtime does with its 288x288 probabilities;
            bool and integer masks by nearest neighbour (nothing finer is left).
        frame_hw: the frame's ``(H, W)``, pixels.
        score_threshold: keep detections scoring above it.

    Returns:
        ``(H, W)`` bool union of the kept masks and their highest score.

    Raises:
        ValueError: inconsistent shapes.
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    m = np.asarray(masks)
    if m.ndim == 4:
        m = m[:, 0]
    if m.ndim != 3 or m.shape[0] != s.shape[0]:
        msg = f"masks {np.shape(masks)} does not match scores {np.shape(scores)}"
        raise ValueError(msg)
    h, w = frame_hw
    union = np.zeros((h, w), dtype=np.bool_)
    keep = np.flatnonzero(np.isfinite(s) & (s > score_threshold))
    for q in keep:
        mq = m[q]
        if mq.dtype == np.bool_ or np.issubdtype(mq.dtype, np.integer):
            b = mq if mq.dtype == np.bool_ else mq != 0
            if b.shape != (h, w):
                nearest = cv2.INTER_NEAREST
                b = cv2.resize(b.view(np.uint8), (w, h), interpolation=nearest).view(np.bool_)
        else:
            prob: npt.NDArray[Any] = np.ascontiguousarray(mq, dtype=np.float32)
            if prob.shape != (h, w):
                # Thresholding first and then upscaling gives blocks of the mask's
                # pixels (3.8 frame pixels per 288-grid cell on a 1080p frame).
                prob = cv2.resize(prob, (w, h), interpolation=cv2.INTER_LINEAR)
            b = prob > 0.5
        union |= b
    best = float(np.clip(s[keep].max(), 0.0, 1.0)) if keep.size else 0.0
    return union, best


def decoder_format(output_names: Sequence[str], *, path: str = DECODER_FILE) -> DecoderFormat:
    """Which export the decoder is, by its output names (``path``: the file, for the error).

    Raises:
        ModelFilesError: neither the raw (samexporter 0.5) nor the thresholded outputs.
    """
    names = set(output_names)
    if all(n in names for n in RAW_OUTPUTS):
        return "raw"
    if all(n in names for n in THRESHOLDED_OUTPUTS):
        return "thresholded"
    msg = (
        f"SAM3 decoder outputs {sorted(names)}: neither samexporter 0.5's raw "
        f"{[*RAW_OUTPUTS, PRESENCE_OUTPUT]} nor the older thresholded {list(THRESHOLDED_OUTPUTS)}"
    )
    raise ModelFilesError(msg, path=path)


def parse_device(device: str) -> tuple[Literal["cpu", "cuda"], int]:
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"`` -> (kind, GPU index).

    Raises:
        ValueError: anything else.
    """
    d = device.strip().lower()
    if d == "cpu":
        return "cpu", 0
    if d == "cuda":
        return "cuda", 0
    if d.startswith("cuda:") and d[5:].isdigit():
        return "cuda", int(d[5:])
    msg = f"device must be 'cpu', 'cuda' or 'cuda:N', got {device!r}"
    raise ValueError(msg)


# --- the backend --------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, slots=True)
class Sam3Timings:
    """Where one ``segment`` call spent its time, seconds.

    ``preprocess_s`` and ``postprocess_s`` are this module's work (resize to
    the model and tokenising; thresholds, resizes and unions); the other
    three are the models (ONNX Runtime calls, feeds and device copies
    included).
    """

    preprocess_s: float
    image_encoder_s: float
    language_encoder_s: float
    decoder_s: float
    postprocess_s: float
    processing_cpu_s: float
    """CPU time of this thread in pre- and post-processing (without the time
    other processes held the core)."""
    prompts_encoded: int
    """Prompts that missed the text cache and ran the language encoder."""

    @property
    def model_s(self) -> float:
        """Seconds inside the three models."""
        return self.image_encoder_s + self.language_encoder_s + self.decoder_s

    @property
    def processing_s(self) -> float:
        """Seconds of pre- and post-processing (everything but the models)."""
        return self.preprocess_s + self.postprocess_s


class _StageClock:
    """Wall and thread-CPU seconds per stage name, each :meth:`lap` charged to one stage."""

    def __init__(self) -> None:
        self.wall: defaultdict[str, float] = defaultdict(float)
        self.cpu: defaultdict[str, float] = defaultdict(float)
        self._wall = time.perf_counter()
        self._cpu = time.thread_time()

    def lap(self, stage: str) -> None:
        wall, cpu = time.perf_counter(), time.thread_time()
        self.wall[stage] += wall - self._wall
        self.cpu[stage] += cpu - self._cpu
        self._wall, self._cpu = wall, cpu


def _static_dim(dim: object) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


class Sam3OnnxSegmenter:
    """:class:`~workers.perception.protocols.Segmenter` over a samexporter SAM3 export.

    Args:
        model_dir: folder with the three ``.onnx`` files (and their ``.onnx.data``).
        device: ``"cpu"``, ``"cuda"`` or ``"cuda:N"`` (the CUDA execution
            provider of ``onnxruntime-gpu``, CPU as its fallback for odd ops).
        vocab_path: the CLIP vocabulary (file or folder); default: looked up
            in ``model_dir``, then in installed packages
            (:func:`~workers.perception.clip_tokenizer.find_vocabulary`).
        score_threshold: a query counts when its score is above it (SAM3: 0.5).
        mask_threshold: a pixel counts when its mask probability is above it.
        text_cache_size: prompts whose text features are kept (LRU).
        intra_op_threads: ONNX Runtime threads per model call (None: its default).
        tokenizer: use this tokenizer instead of loading a vocabulary.

    Raises:
        ModelFilesError: the folder, a model file or the vocabulary is missing
            or does not load; or the graphs' names are not SAM3's.
        BackendUnavailableError: CUDA was asked for and onnxruntime cannot use it.
        ValueError: a bad threshold, cache size or device string.
    """

    def __init__(
        self,
        model_dir: str | os.PathLike[str],
        *,
        device: str = "cpu",
        vocab_path: str | os.PathLike[str] | None = None,
        score_threshold: float = 0.5,
        mask_threshold: float = 0.5,
        text_cache_size: int = 256,
        intra_op_threads: int | None = None,
        tokenizer: ClipTokenizer | None = None,
    ) -> None:
        _check_probability("score_threshold", score_threshold)
        _check_probability("mask_threshold", mask_threshold)
        if text_cache_size < 1:
            msg = f"text_cache_size must be >= 1, got {text_cache_size}"
            raise ValueError(msg)
        self.device_kind, self.device_id = parse_device(device)
        self.model_dir = Path(model_dir)
        self.score_threshold = float(score_threshold)
        self.mask_threshold = float(mask_threshold)
        self.text_cache_size = int(text_cache_size)
        paths = self._check_folder()
        self.tokenizer = (
            tokenizer
            if tokenizer is not None
            else load_tokenizer(vocab_path=vocab_path, model_dir=self.model_dir)
        )
        import onnxruntime as ort  # ~0.2 s; imported only when a SAM3 backend is built

        self._ort = ort
        providers = self._providers(ort)
        options = ort.SessionOptions()
        # Errors only: real exports log pages of harmless optimiser notes at load.
        options.log_severity_level = 3
        if intra_op_threads is not None:
            options.intra_op_num_threads = int(intra_op_threads)
        self._image = self._open(ort, paths[0], options, providers)
        self._language = self._open(ort, paths[1], options, providers)
        self._decoder = self._open(ort, paths[2], options, providers)
        self._introspect()
        self._lock = threading.Lock()
        self._text_cache: OrderedDict[tuple[int, ...], dict[str, Any]] = OrderedDict()
        self._closed = False
        self.calls = 0
        """Completed ``segment`` calls."""
        self.text_cache_hits = 0
        """Prompts answered from the text-feature cache."""
        self.last_timings: Sam3Timings | None = None
        """Stage times of the latest call."""

    # -- loading ------------------------------------------------------------------------

    def _check_folder(self) -> tuple[Path, Path, Path]:
        d = self.model_dir
        if not d.is_dir():
            msg = (
                f"SAM3 model folder not found: {d} (want samexporter's export: "
                f"{', '.join(MODEL_FILES)} with their .onnx.data)"
            )
            raise ModelFilesError(msg, path=str(d))
        paths = tuple(d / name for name in MODEL_FILES)
        missing = [p for p in paths if not p.is_file()]
        if missing:
            msg = (
                f"SAM3 model folder {d} is incomplete: missing "
                f"{', '.join(p.name for p in missing)} (want {', '.join(MODEL_FILES)})"
            )
            raise ModelFilesError(msg, path=str(missing[0]))
        return paths[0], paths[1], paths[2]

    def _providers(self, ort: Any) -> list[Any]:
        if self.device_kind == "cpu":
            return ["CPUExecutionProvider"]
        available = ort.get_available_providers()
        if "CUDAExecutionProvider" not in available:
            msg = (
                "device 'cuda' needs onnxruntime's CUDAExecutionProvider (install "
                f"onnxruntime-gpu); this onnxruntime has {', '.join(available)}"
            )
            raise BackendUnavailableError(msg)
        return [("CUDAExecutionProvider", {"device_id": self.device_id}), "CPUExecutionProvider"]

    def _open(self, ort: Any, path: Path, options: Any, providers: list[Any]) -> Any:
        try:
            session = ort.InferenceSession(str(path), sess_options=options, providers=providers)
        # onnxruntime's pybind errors (InvalidProtobuf, NoSuchFile, Fail, ...)
        # share no base class below Exception: translate them all here.
        except Exception as exc:
            data = path.with_name(path.name + ".data")
            hint = "" if data.is_file() else f" (its weights {data.name} are not beside it?)"
            msg = f"cannot load {path}{hint}: {exc}"
            raise ModelFilesError(msg, path=str(path)) from None
        if self.device_kind == "cuda" and "CUDAExecutionProvider" not in session.get_providers():
            msg = (
                f"onnxruntime could not start CUDA for {path.name} (it fell back to "
                f"{session.get_providers()}): check the CUDA and cuDNN libraries"
            )
            raise BackendUnavailableError(msg)
        return session

    def _introspect(self) -> None:
        """Read names, shapes and types from the graphs; reject graphs that are not SAM3's."""
        img_in = self._image.get_inputs()
        if len(img_in) != 1 or len(img_in[0].shape) not in (3, 4):
            got = [(i.name, i.shape) for i in img_in]
            msg = f"{IMAGE_ENCODER_FILE} must take one image [3,H,W], got {got}"
            raise ModelFilesError(msg, path=str(self.model_dir / IMAGE_ENCODER_FILE))
        self._image_input = img_in[0].name
        shape = img_in[0].shape
        self._image_batched = len(shape) == 4
        h, w = shape[-2], shape[-1]
        self.image_size = (
            _static_dim(h) or DEFAULT_IMAGE_SIZE,
            _static_dim(w) or DEFAULT_IMAGE_SIZE,
        )
        """The encoder's input ``(h, w)``, pixels (from the graph; 1008 when symbolic)."""
        if img_in[0].type not in ("tensor(uint8)", "tensor(float)"):
            msg = f"{IMAGE_ENCODER_FILE} takes {img_in[0].type}; SAM3 exports take uint8 or float"
            raise ModelFilesError(msg, path=str(self.model_dir / IMAGE_ENCODER_FILE))
        self._image_float = img_in[0].type == "tensor(float)"

        lang_in = self._language.get_inputs()
        if len(lang_in) != 1:
            got_names = [i.name for i in lang_in]
            msg = f"{LANGUAGE_ENCODER_FILE} must take one tokens input, got {got_names}"
            raise ModelFilesError(msg, path=str(self.model_dir / LANGUAGE_ENCODER_FILE))
        self._tokens_input = lang_in[0].name
        token_types = {"tensor(int64)": np.int64, "tensor(int32)": np.int32}
        if lang_in[0].type not in token_types:
            msg = f"{LANGUAGE_ENCODER_FILE} takes {lang_in[0].type} tokens; want int64 (or int32)"
            raise ModelFilesError(msg, path=str(self.model_dir / LANGUAGE_ENCODER_FILE))
        self._tokens_dtype = token_types[lang_in[0].type]
        tshape = lang_in[0].shape
        self.context_length = (_static_dim(tshape[-1]) if tshape else None) or CONTEXT_LENGTH
        lang_out = [o.name for o in self._language.get_outputs()]
        missing_lang = [n for n in LANGUAGE_NAMES if n not in lang_out]

        dec_in = {i.name: i for i in self._decoder.get_inputs()}
        unknown = sorted(set(dec_in) - DECODER_INPUTS)
        if unknown:
            msg = f"{DECODER_FILE} takes inputs this backend does not know: {unknown}"
            raise ModelFilesError(msg, path=str(self.model_dir / DECODER_FILE))
        self._decoder_inputs = frozenset(dec_in)
        self._vision_needed = tuple(n for n in VISION_NAMES if n in dec_in)
        img_out = {o.name for o in self._image.get_outputs()}
        absent = [n for n in self._vision_needed if n not in img_out]
        if absent:
            msg = f"{DECODER_FILE} needs {absent}, which {IMAGE_ENCODER_FILE} does not output"
            raise ModelFilesError(msg, path=str(self.model_dir / IMAGE_ENCODER_FILE))
        self._language_needed = tuple(
            (src, dst) for src, dst in LANGUAGE_NAMES.items() if dst in dec_in
        )
        if any(src in missing_lang for src, _ in self._language_needed):
            msg = f"{LANGUAGE_ENCODER_FILE} lacks outputs {missing_lang}"
            raise ModelFilesError(msg, path=str(self.model_dir / LANGUAGE_ENCODER_FILE))
        dec_out = [o.name for o in self._decoder.get_outputs()]
        self.decoder_format = decoder_format(dec_out, path=str(self.model_dir / DECODER_FILE))
        """``"raw"`` (samexporter 0.5) or ``"thresholded"`` (older exports)."""
        if self.decoder_format == "raw":
            self._decoder_outputs: tuple[str, ...] = (
                *RAW_OUTPUTS,
                *((PRESENCE_OUTPUT,) if PRESENCE_OUTPUT in dec_out else ()),
            )
        else:
            self._decoder_outputs = ("scores", "masks")
        # Geometric prompt slots: the export traces a fixed count (SAM3: 8);
        # all padded (box_masks True) means "text only". Any of the three
        # inputs tells the count (onnxsim may have dropped the others).
        dims = (
            (dec_in["box_coords"].shape[:1] if "box_coords" in dec_in else []),
            (dec_in["box_labels"].shape[:1] if "box_labels" in dec_in else []),
            (dec_in["box_masks"].shape[1:2] if "box_masks" in dec_in else []),
        )
        slots = next((s for d in dims for s in map(_static_dim, d) if s is not None), None)
        n = slots or 1
        self._prompt_feed: dict[str, npt.NDArray[Any]] = {
            "box_coords": np.zeros((n, 1, 4), dtype=np.float32),
            "box_labels": np.ones((n, 1), dtype=np.int64),
            "box_masks": np.ones((1, n), dtype=np.bool_),
        }

    # -- running ------------------------------------------------------------------------

    @property
    def _out_device(self) -> str:
        return "cuda" if self.device_kind == "cuda" else "cpu"

    def _run_image(self, image: npt.NDArray[Any]) -> dict[str, Any]:
        binding = self._image.io_binding()
        binding.bind_cpu_input(self._image_input, image)
        for name in self._vision_needed:
            binding.bind_output(name, self._out_device, self.device_id)
        self._image.run_with_iobinding(binding)
        return dict(zip(self._vision_needed, binding.get_outputs(), strict=True))

    def _tokens(self, prompt: str) -> npt.NDArray[np.int64]:
        return self.tokenizer.tokenize(prompt, context_length=self.context_length, truncate=True)

    def _text_features(self, tokens: npt.NDArray[np.int64]) -> tuple[dict[str, Any], bool]:
        """The decoder's language inputs for ``tokens`` (device values); True if encoded now."""
        key = tuple(int(t) for t in tokens)
        with self._lock:
            hit = self._text_cache.get(key)
            if hit is not None:
                self._text_cache.move_to_end(key)
                self.text_cache_hits += 1
                return hit, False
        binding = self._language.io_binding()
        binding.bind_cpu_input(self._tokens_input, tokens[None, :].astype(self._tokens_dtype))
        for src, _dst in self._language_needed:
            binding.bind_output(src, self._out_device, self.device_id)
        self._language.run_with_iobinding(binding)
        features = {
            dst: value
            for (_src, dst), value in zip(self._language_needed, binding.get_outputs(), strict=True)
        }
        with self._lock:
            self._text_cache[key] = features
            while len(self._text_cache) > self.text_cache_size:
                self._text_cache.popitem(last=False)
        return features, True

    def _run_decoder(
        self, vision: Mapping[str, Any], text: Mapping[str, Any], frame_hw: tuple[int, int]
    ) -> list[npt.NDArray[Any]]:
        binding = self._decoder.io_binding()
        for name, value in (*vision.items(), *text.items()):
            binding.bind_ortvalue_input(name, value)
        for name, array in self._prompt_feed.items():
            if name in self._decoder_inputs:
                binding.bind_cpu_input(name, array)
        for name, size in zip(SIZE_NAMES, frame_hw, strict=True):
            if name in self._decoder_inputs:
                binding.bind_cpu_input(name, np.array(size, dtype=np.int64))
        for name in self._decoder_outputs:
            binding.bind_output(name, "cpu")
        self._decoder.run_with_iobinding(binding)
        outputs: list[npt.NDArray[Any]] = binding.copy_outputs_to_cpu()
        return outputs

    def _postprocess(
        self, outputs: Sequence[npt.NDArray[Any]], frame_hw: tuple[int, int]
    ) -> tuple[npt.NDArray[np.bool_], float]:
        if self.decoder_format == "raw":
            presence = outputs[2] if len(outputs) > 2 else None
            return raw_to_material(
                outputs[0],
                outputs[1],
                presence,
                frame_hw,
                score_threshold=self.score_threshold,
                mask_threshold=self.mask_threshold,
            )
        return thresholded_to_material(
            outputs[0], outputs[1], frame_hw, score_threshold=self.score_threshold
        )

    def _model_input(self, rgb: npt.NDArray[np.uint8]) -> npt.NDArray[Any]:
        chw = preprocess_image(rgb, self.image_size)
        image: npt.NDArray[Any] = chw
        if self._image_float:
            # An export without the normalisation inside: apply SAM3's (x/255 - 0.5) / 0.5.
            image = chw.astype(np.float32) * np.float32(2.0 / 255.0) - np.float32(1.0)
        return image[None] if self._image_batched else image

    def segment_blocking(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str]
    ) -> tuple[SegmentationOutput, Sam3Timings]:
        """:meth:`segment` in the calling thread, with its stage times.

        Raises:
            ValueError, TypeError: ``rgb`` is not an RGB image, a prompt not a string.
            SegmenterError: closed, or a model call or its outputs failed.
        """
        check_rgb(rgb)
        check_prompts(prompts)
        if self._closed:
            msg = "Sam3OnnxSegmenter is closed"
            raise SegmenterError(msg)
        t_start = time.perf_counter()
        h, w = rgb.shape[:2]
        k = len(prompts)
        masks = np.zeros((k, h, w), dtype=np.bool_)
        confidences = np.zeros(k, dtype=np.float32)
        clock = _StageClock()
        encoded = 0
        stage = IMAGE_ENCODER_FILE
        try:
            image = self._model_input(rgb)
            clock.lap("pre")
            vision = self._run_image(image) if k else {}
            clock.lap("image")
            done: dict[str, int] = {}
            for i, prompt in enumerate(prompts):
                if prompt in done:  # the same material twice: one decoder run
                    masks[i] = masks[done[prompt]]
                    confidences[i] = confidences[done[prompt]]
                    continue
                done[prompt] = i
                if not prompt.strip():
                    continue  # names nothing: an empty mask, not SAM3's "anything" answer
                stage = "tokenizing"
                tokens = self._tokens(prompt)
                clock.lap("pre")
                stage = LANGUAGE_ENCODER_FILE
                text, fresh = self._text_features(tokens)
                encoded += int(fresh)
                clock.lap("language")
                stage = DECODER_FILE
                outputs = self._run_decoder(vision, text, (h, w))
                clock.lap("decoder")
                stage = "post-processing"
                masks[i], conf = self._postprocess(outputs, (h, w))
                confidences[i] = np.float32(min(1.0, max(0.0, conf)))
                clock.lap("post")
        except (SegmenterError, TypeError):
            raise
        # onnxruntime raises its own pybind types (no common base): the model
        # call is the boundary where they become SegmenterError.
        except Exception as exc:
            msg = f"SAM3 {stage} failed on a {w}x{h} frame with prompts {list(prompts)}: {exc}"
            raise SegmenterError(msg) from None
        timings = Sam3Timings(
            preprocess_s=clock.wall["pre"],
            image_encoder_s=clock.wall["image"],
            language_encoder_s=clock.wall["language"],
            decoder_s=clock.wall["decoder"],
            postprocess_s=clock.wall["post"],
            processing_cpu_s=clock.cpu["pre"] + clock.cpu["post"],
            prompts_encoded=encoded,
        )
        with self._lock:
            self.last_timings = timings
            self.calls += 1
        out = SegmentationOutput(
            prompts=tuple(prompts),
            masks=masks,
            confidences=confidences,
            latency_s=time.perf_counter() - t_start,
        )
        return out, timings

    async def segment(
        self, rgb: npt.NDArray[np.uint8], prompts: Sequence[str], *, stamp_ns: int = 0
    ) -> SegmentationOutput:
        """One mask and confidence per prompt (see the module docstring); ``stamp_ns`` unused.

        The models run in a worker thread; concurrent calls are safe (ONNX
        Runtime sessions run in parallel). A prompt longer than the model's
        context (32 tokens) is cut, keeping its first 30 tokens; an empty or
        blank prompt gets an empty mask and confidence 0.

        Raises:
            ValueError, TypeError: bad image or prompts.
            SegmenterError: closed, or a model call failed.
        """
        check_rgb(rgb)
        out, _ = await asyncio.to_thread(self.segment_blocking, rgb, tuple(prompts))
        return out

    async def aclose(self) -> None:
        """Mark closed and drop the text cache; later calls raise SegmenterError.

        The sessions (the weights) are freed with the object: a call still
        running in its thread keeps using them until it ends.
        """
        self._closed = True
        with self._lock:
            self._text_cache.clear()

    def __repr__(self) -> str:
        return (
            f"Sam3OnnxSegmenter({str(self.model_dir)!r}, device={self.device_kind!r}, "
            f"format={self.decoder_format!r}, image_size={self.image_size})"
        )
