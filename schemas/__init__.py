"""travmap wire formats: versioned msgpack messages with numpy payloads.

``schemas.messages`` holds the frozen message classes, ``schemas.codec`` the
pure ``encode`` / ``decode`` functions, ``schemas.errors`` what decoding
raises, ``schemas.grid`` the ``GridSpec`` shared with the kernels,
``schemas.windows`` how a changed window is cut from and pasted into a grid.
"""

from schemas.codec import decode, encode
from schemas.errors import (
    MalformedMessageError,
    SchemaError,
    UnexpectedSchemaError,
    UnknownSchemaError,
    UnsupportedVersionError,
)
from schemas.grid import GridSpec
from schemas.messages import (
    LAYER_KINDS,
    MESSAGE_TYPES,
    CameraInfo,
    CellExplanationMsg,
    CellQuery,
    DepthImage,
    GridMap,
    GridWindow,
    Health,
    Image,
    MaterialEstimate,
    MaterialInfo,
    Message,
    PointCloud,
    RecognizeRequest,
    RecognizeResult,
    SegmentationRequest,
    SegmentationResult,
    Transform,
    Twist,
)

__all__ = [
    "LAYER_KINDS",
    "MESSAGE_TYPES",
    "CameraInfo",
    "CellExplanationMsg",
    "CellQuery",
    "DepthImage",
    "GridMap",
    "GridSpec",
    "GridWindow",
    "Health",
    "Image",
    "MalformedMessageError",
    "MaterialEstimate",
    "MaterialInfo",
    "Message",
    "PointCloud",
    "RecognizeRequest",
    "RecognizeResult",
    "SchemaError",
    "SegmentationRequest",
    "SegmentationResult",
    "Transform",
    "Twist",
    "UnexpectedSchemaError",
    "UnknownSchemaError",
    "UnsupportedVersionError",
    "decode",
    "encode",
]
