"""Tiny ONNX graphs in SAM3's export format, for tests and ``travmap bench sam3``.

The three graphs carry the exact input and output names, dtypes and ranks of
samexporter 0.5.0's export (INTEROP.md) at small sizes, and compute outputs
the caller chose, so the real :class:`~.sam3_onnx.Sam3OnnxSegmenter` runs
through onnxruntime against known answers:

* image encoder: ``image`` uint8 ``[3, S, S]`` (or float, or batched, or
  symbolic) -> the six ``vision_pos_enc_*``/``backbone_fpn_*`` maps, each
  filled with the image's mean value (so the decoder can see the image);
* language encoder: ``tokens`` int64 ``[1, 32]`` -> ``text_attention_mask``
  (``tokens == 0``), ``text_memory`` and ``text_embeds`` carrying the token
  ids as floats;
* decoder: picks row ``r = tokens[1] % rows`` (the prompt's first token) of
  the caller's tables: ``pred_logits = logits[r]``, ``presence_logit_dec =
  presence[r]`` (minus 100 unless every ``box_masks`` entry is True),
  ``pred_masks = masks[r] + image_gain[r] * (mean(image) / 255 - 0.5)``;
  or, in the older thresholded format, ``scores = sigmoid(logits[r]) *
  sigmoid(presence[r])`` and ``masks = masks[r] > 0`` resized (nearest) to
  ``original_height x original_width``.

Needs the ``onnx`` package (the ``dev`` extra).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from workers.perception.clip_tokenizer import MERGES_FILE, ClipTokenizer
from workers.perception.sam3_onnx import DECODER_FILE, IMAGE_ENCODER_FILE, LANGUAGE_ENCODER_FILE

__all__ = ["TINY_MERGES", "TinySam3", "tiny_tokenizer", "write_merges", "write_tiny_sam3"]

OPSET = 17
IR_VERSION = 9  # what onnxruntime >= 1.17 reads

TINY_MERGES: tuple[tuple[str, str], ...] = (
    ("g", "r"),
    ("gr", "a"),
    ("s", "s</w>"),
    ("gra", "ss</w>"),
    ("s", "n"),
    ("sn", "o"),
    ("sno", "w</w>"),
    ("r", "o"),
    ("ro", "c"),
    ("roc", "k</w>"),
)
"""A small merges list: ``grass``, ``snow`` and ``rock`` become one id each
(515, 518 and 521; start 522, end 523); other words stay byte pieces."""


def tiny_tokenizer() -> ClipTokenizer:
    """The tokenizer of :data:`TINY_MERGES`."""
    return ClipTokenizer.from_merges(TINY_MERGES, source="TINY_MERGES")


def write_merges(path: str | os.PathLike[str], merges: Sequence[tuple[str, str]]) -> Path:
    """Write ``merges`` as a CLIP merges file (gzip when the name ends ``.gz``)."""
    import gzip

    p = Path(path)
    text = "#version: 0.2\n" + "".join(f"{a} {b}\n" for a, b in merges)
    if p.suffix == ".gz":
        with gzip.open(p, "wt", encoding="utf-8") as f:
            f.write(text)
    else:
        p.write_text(text, encoding="utf-8")
    return p


@dataclass(frozen=True, kw_only=True, eq=False)
class TinySam3:
    """What the tiny graphs compute; the tables' first axis is the row ``tokens[1] % rows``.

    Attributes:
        logits: ``(rows, Q)`` query logits.
        masks: ``(rows, Q, m, m)`` mask logits.
        presence: ``(rows,)`` presence logits.
        image_gain: ``(rows,)`` weight of the image mean in the mask logits.
        image_size: encoder input side ``S``; None for symbolic dims.
        image_dtype: the encoder's input type (SAM3: uint8).
        batched_image: ``[1, 3, S, S]`` instead of ``[3, S, S]``.
        decoder_format: ``"raw"`` (samexporter 0.5) or ``"thresholded"``.
        drop_inputs: decoder inputs left out (as onnxsim drops unused ones).
        extra_inputs: decoder inputs added that no SAM3 export has.
        drop_outputs: decoder outputs left out (an export without a presence head).
        box_slots: geometric prompt slots (SAM3: 8).
        features: channels of the text features (SAM3: 256 and 1024).
    """

    logits: npt.NDArray[np.float32]
    masks: npt.NDArray[np.float32]
    presence: npt.NDArray[np.float32]
    image_gain: npt.NDArray[np.float32] | None = None
    image_size: int | None = 28
    image_dtype: Literal["uint8", "float32"] = "uint8"
    batched_image: bool = False
    decoder_format: Literal["raw", "thresholded"] = "raw"
    drop_inputs: tuple[str, ...] = ()
    extra_inputs: tuple[str, ...] = ()
    drop_outputs: tuple[str, ...] = ()
    box_slots: int = 8
    features: tuple[int, int] = (4, 8)
    _gain: npt.NDArray[np.float32] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        rows, q = self.logits.shape
        if self.masks.shape[:2] != (rows, q) or self.masks.ndim != 4:
            msg = f"masks must be ({rows}, {q}, m, m), got {self.masks.shape}"
            raise ValueError(msg)
        if self.presence.shape != (rows,):
            msg = f"presence must be ({rows},), got {self.presence.shape}"
            raise ValueError(msg)
        gain = np.zeros(rows, np.float32) if self.image_gain is None else self.image_gain
        object.__setattr__(self, "_gain", np.asarray(gain, np.float32))

    @property
    def rows(self) -> int:
        """Rows of the tables."""
        return int(self.logits.shape[0])


def _model(graph: Any) -> Any:
    from onnx import helper

    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = IR_VERSION
    return model


def _image_encoder(spec: TinySam3) -> Any:
    from onnx import TensorProto, helper, numpy_helper

    s: int | str = spec.image_size if spec.image_size is not None else "S"
    shape: list[int | str] = [3, s, s]
    if spec.batched_image:
        shape = [1, *shape]
    dtype = TensorProto.UINT8 if spec.image_dtype == "uint8" else TensorProto.FLOAT
    nodes = [helper.make_node("Cast", ["image"], ["x"], to=TensorProto.FLOAT)]
    if spec.image_dtype == "float32":  # undo SAM3's normalisation: back to 0..255
        nodes += [
            helper.make_node("Mul", ["x", "half"], ["x1"]),
            helper.make_node("Add", ["x1", "half"], ["x2"]),
            helper.make_node("Mul", ["x2", "c255"], ["x3"]),
        ]
        src = "x3"
    else:
        src = "x"
    nodes.append(helper.make_node("ReduceMean", [src], ["mean"], keepdims=0))
    nodes.append(helper.make_node("Reshape", ["mean", "one4"], ["mean4"]))
    outputs = []
    # The real maps are [1, 256, 288|144|72, ...]; small here, same rank and names.
    for k, (name, side) in enumerate(
        (
            ("vision_pos_enc_0", 8),
            ("vision_pos_enc_1", 4),
            ("vision_pos_enc_2", 2),
            ("backbone_fpn_0", 8),
            ("backbone_fpn_1", 4),
            ("backbone_fpn_2", 2),
        )
    ):
        nodes.append(helper.make_node("Expand", ["mean4", f"shape{k}"], [name]))
        outputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, [1, 2, side, side]))
    if spec.image_dtype == "float32":
        inits = [
            numpy_helper.from_array(np.array(0.5, np.float32), "half"),
            numpy_helper.from_array(np.array(255.0, np.float32), "c255"),
        ]
    else:
        inits = []
    inits += [
        numpy_helper.from_array(np.array([1, 1, 1, 1], np.int64), "one4"),
        *(
            numpy_helper.from_array(np.array([1, 2, side, side], np.int64), f"shape{k}")
            for k, side in enumerate((8, 4, 2, 8, 4, 2))
        ),
    ]
    graph = helper.make_graph(
        nodes,
        "sam3_image_encoder_tiny",
        [helper.make_tensor_value_info("image", dtype, shape)],
        outputs,
        inits,
    )
    return _model(graph)


def _language_encoder(spec: TinySam3) -> Any:
    from onnx import TensorProto, helper, numpy_helper

    d_mem, d_emb = spec.features
    nodes = [
        helper.make_node("Equal", ["tokens", "zero"], ["text_attention_mask"]),
        helper.make_node("Transpose", ["tokens"], ["t"], perm=[1, 0]),  # [32, 1]
        helper.make_node("Cast", ["t"], ["tf"], to=TensorProto.FLOAT),
        helper.make_node("Unsqueeze", ["tf", "axis2"], ["t3"]),  # [32, 1, 1]
        helper.make_node("Expand", ["t3", "mem_shape"], ["text_memory"]),
        helper.make_node("Expand", ["t3", "emb_shape"], ["text_embeds"]),
    ]
    inits = [
        numpy_helper.from_array(np.array(0, np.int64), "zero"),
        numpy_helper.from_array(np.array([2], np.int64), "axis2"),
        numpy_helper.from_array(np.array([32, 1, d_mem], np.int64), "mem_shape"),
        numpy_helper.from_array(np.array([32, 1, d_emb], np.int64), "emb_shape"),
    ]
    graph = helper.make_graph(
        nodes,
        "sam3_language_encoder_tiny",
        [helper.make_tensor_value_info("tokens", TensorProto.INT64, [1, 32])],
        [
            helper.make_tensor_value_info("text_attention_mask", TensorProto.BOOL, [1, 32]),
            helper.make_tensor_value_info("text_memory", TensorProto.FLOAT, [32, 1, d_mem]),
            helper.make_tensor_value_info("text_embeds", TensorProto.FLOAT, [32, 1, d_emb]),
        ],
        inits,
    )
    return _model(graph)


def _decoder(spec: TinySam3) -> Any:
    from onnx import TensorProto, helper, numpy_helper

    d_mem, d_emb = spec.features
    q = spec.logits.shape[1]
    n = spec.box_slots
    f = TensorProto.FLOAT
    declared = [
        helper.make_tensor_value_info("original_height", TensorProto.INT64, []),
        helper.make_tensor_value_info("original_width", TensorProto.INT64, []),
        helper.make_tensor_value_info("vision_pos_enc_0", f, [1, 2, 8, 8]),
        helper.make_tensor_value_info("vision_pos_enc_1", f, [1, 2, 4, 4]),
        helper.make_tensor_value_info("vision_pos_enc_2", f, [1, 2, 2, 2]),
        helper.make_tensor_value_info("backbone_fpn_0", f, [1, 2, 8, 8]),
        helper.make_tensor_value_info("backbone_fpn_1", f, [1, 2, 4, 4]),
        helper.make_tensor_value_info("backbone_fpn_2", f, [1, 2, 2, 2]),
        helper.make_tensor_value_info("language_mask", TensorProto.BOOL, [1, 32]),
        helper.make_tensor_value_info("language_features", f, [32, 1, d_mem]),
        helper.make_tensor_value_info("language_embeds", f, [32, 1, d_emb]),
        helper.make_tensor_value_info("box_coords", f, [n, 1, 4]),
        helper.make_tensor_value_info("box_labels", TensorProto.INT64, [n, 1]),
        helper.make_tensor_value_info("box_masks", TensorProto.BOOL, [1, n]),
        *(helper.make_tensor_value_info(name, f, [1]) for name in spec.extra_inputs),
    ]
    needed = {"language_features", "backbone_fpn_0", "box_masks"}
    if spec.decoder_format == "thresholded":
        needed |= {"original_height", "original_width"}
    dropped = set(spec.drop_inputs)
    if dropped & needed:
        msg = f"the tiny decoder reads {sorted(needed)}; cannot drop {sorted(dropped & needed)}"
        raise ValueError(msg)
    inputs = [v for v in declared if v.name not in dropped]
    h = helper.make_node
    nodes = [
        # row = first prompt token % rows
        h("Slice", ["language_features", "s_start", "s_end"], ["tok"]),
        h("Reshape", ["tok", "flat1"], ["tok1"]),
        h("Cast", ["tok1"], ["tok_i"], to=TensorProto.INT64),
        h("Mod", ["tok_i", "rows"], ["row"]),
        h("Gather", ["logit_table", "row"], ["lg"], axis=0),  # [1, Q]
        h("Gather", ["presence_table", "row"], ["pr1"], axis=0),  # [1]
        h("Gather", ["mask_table", "row"], ["mk"], axis=0),  # [1, Q, m, m]
        h("Gather", ["gain_table", "row"], ["gain"], axis=0),  # [1]
        # box_masks must be all True (text only), else the presence collapses
        h("Cast", ["box_masks"], ["bm"], to=f),
        h("ReduceMin", ["bm"], ["bm_min"], keepdims=0),
        h("Sub", ["bm_min", "one"], ["bm_off"]),
        h("Mul", ["bm_off", "hundred"], ["bm_pen"]),
        h("Add", ["pr1", "bm_pen"], ["pr"]),
        # the image's mean reaches the masks through backbone_fpn_0
        h("ReduceMean", ["backbone_fpn_0"], ["img_mean"], keepdims=0),
        h("Div", ["img_mean", "c255"], ["img_n"]),
        h("Sub", ["img_n", "half"], ["img_c"]),
        h("Mul", ["gain", "img_c"], ["shift"]),
        h("Add", ["mk", "shift"], ["mlog"]),
    ]
    inits = [
        numpy_helper.from_array(np.array([1, 0, 0], np.int64), "s_start"),
        numpy_helper.from_array(np.array([2, 1, 1], np.int64), "s_end"),
        numpy_helper.from_array(np.array([1], np.int64), "flat1"),
        numpy_helper.from_array(np.array([spec.rows], np.int64), "rows"),
        numpy_helper.from_array(np.ascontiguousarray(spec.logits, np.float32), "logit_table"),
        numpy_helper.from_array(np.ascontiguousarray(spec.presence, np.float32), "presence_table"),
        numpy_helper.from_array(np.ascontiguousarray(spec.masks, np.float32), "mask_table"),
        numpy_helper.from_array(spec._gain, "gain_table"),
        numpy_helper.from_array(np.array(1.0, np.float32), "one"),
        numpy_helper.from_array(np.array(100.0, np.float32), "hundred"),
        numpy_helper.from_array(np.array(255.0, np.float32), "c255"),
        numpy_helper.from_array(np.array(0.5, np.float32), "half"),
    ]
    m = spec.masks.shape[2]
    if spec.decoder_format == "raw":
        nodes += [
            h("Unsqueeze", ["lg", "axis2"], ["pred_logits"]),
            h("Reshape", ["pr", "shape11"], ["presence_logit_dec"]),
            h("Identity", ["mlog"], ["pred_masks"]),
            h("Expand", ["box_const", "box_shape"], ["pred_boxes"]),
        ]
        inits += [
            numpy_helper.from_array(np.array([2], np.int64), "axis2"),
            numpy_helper.from_array(np.array([1, 1], np.int64), "shape11"),
            numpy_helper.from_array(np.array([0.5, 0.5, 0.2, 0.2], np.float32), "box_const"),
            numpy_helper.from_array(np.array([1, q, 4], np.int64), "box_shape"),
        ]
        outputs = [
            helper.make_tensor_value_info("pred_boxes", f, [1, q, 4]),
            helper.make_tensor_value_info("pred_logits", f, [1, q, 1]),
            helper.make_tensor_value_info("pred_masks", f, [1, q, m, m]),
            helper.make_tensor_value_info("presence_logit_dec", f, [1, 1]),
        ]
    else:
        nodes += [
            h("Sigmoid", ["lg"], ["sl"]),
            h("Sigmoid", ["pr"], ["sp"]),
            h("Mul", ["sl", "sp"], ["s2"]),
            h("Reshape", ["s2", "flatq"], ["scores"]),
            h("Reshape", ["mlog", "mshape"], ["m4"]),  # [Q, 1, m, m]
            h("Reshape", ["original_height", "flat1"], ["oh"]),
            h("Reshape", ["original_width", "flat1"], ["ow"]),
            h("Concat", ["q1", "oh", "ow"], ["sizes"], axis=0),
            h("Resize", ["m4", "", "", "sizes"], ["mr"], mode="nearest"),
            h("Greater", ["mr", "zero_f"], ["masks"]),
            h("Expand", ["box_const", "box_shape"], ["boxes"]),
        ]
        inits += [
            numpy_helper.from_array(np.array([q], np.int64), "flatq"),
            numpy_helper.from_array(np.array([q, 1, m, m], np.int64), "mshape"),
            numpy_helper.from_array(np.array([q, 1], np.int64), "q1"),
            numpy_helper.from_array(np.array(0.0, np.float32), "zero_f"),
            numpy_helper.from_array(np.array([1.0, 2.0, 3.0, 4.0], np.float32), "box_const"),
            numpy_helper.from_array(np.array([q, 4], np.int64), "box_shape"),
        ]
        outputs = [
            helper.make_tensor_value_info("boxes", f, [q, 4]),
            helper.make_tensor_value_info("scores", f, [q]),
            helper.make_tensor_value_info("masks", TensorProto.BOOL, [q, 1, "H", "W"]),
        ]
    outputs = [o for o in outputs if o.name not in spec.drop_outputs]
    graph = helper.make_graph(nodes, "sam3_decoder_tiny", inputs, outputs, inits)
    return _model(graph)


def write_tiny_sam3(
    folder: str | os.PathLike[str],
    spec: TinySam3,
    *,
    merges: Sequence[tuple[str, str]] | None = TINY_MERGES,
) -> Path:
    """Write the three tiny graphs (and, unless ``merges`` is None, a vocabulary) into ``folder``.

    Returns:
        The folder, ready for ``Sam3OnnxSegmenter(folder)``.
    """
    import onnx

    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    for name, model in (
        (IMAGE_ENCODER_FILE, _image_encoder(spec)),
        (LANGUAGE_ENCODER_FILE, _language_encoder(spec)),
        (DECODER_FILE, _decoder(spec)),
    ):
        onnx.checker.check_model(model)
        onnx.save(model, str(d / name))
    if merges is not None:
        write_merges(d / MERGES_FILE, merges)
    return d
