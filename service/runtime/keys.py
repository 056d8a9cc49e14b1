"""Zenoh key expressions of one travmap deployment, all under ``<prefix>/<robot>/``.

Every key starts with ``root`` = ``<prefix>/<robot>`` (default ``travmap/robot``):

| key under root            | attribute            | payload                      | pattern       |
|---------------------------|----------------------|------------------------------|---------------|
| sensors/lidar             | lidar                | PointCloud                   | pub/sub       |
| sensors/camera/color      | camera_color         | Image                        | pub/sub DROP  |
| sensors/camera/depth      | camera_depth         | DepthImage                   | pub/sub DROP  |
| sensors/camera/info       | camera_info          | CameraInfo                   | pub/sub       |
| sensors/odom              | odom                 | Twist (wheel odometry)       | pub/sub       |
| sensors/cmd_vel           | cmd_vel              | Twist (commanded)            | pub/sub       |
| tf                        | tf                   | Transform (moving frames)    | pub/sub       |
| tf_static                 | tf_static            | Transform (fixed mounts)     | pub/sub       |
| map/traversability        | map_traversability   | GridMap                      | pub/sub BLOCK |
| map/slope                 | map_slope            | GridMap                      | pub/sub BLOCK |
| map/friction              | map_friction         | GridMap                      | pub/sub BLOCK |
| map/confidence            | map_confidence       | GridMap                      | pub/sub BLOCK |
| map/<layer>/window        | window(map key)      | GridWindow                   | pub/sub BLOCK |
| map/<layer>/**            | stream(map key)      | GridMap + GridWindow         | subscribe     |
| map/explain               | map_explain          | CellQuery -> CellExplanation | queryable     |
| map/plan                  | map_plan             | JSON plan request -> reply   | queryable     |
| perception/segment        | perception_segment   | SegmentationRequest/Result   | queryable     |
| perception/segment/<name> | segment_worker(name) | SegmentationRequest/Result   | queryable     |
| perception/recognize/<name> | recognize_worker(name) | RecognizeRequest/Result  | queryable     |
| perception/load/<name>    | worker_load(name)    | Health (in_flight, capacity) | pub/sub       |
| perception/load/*         | worker_loads         | (every worker)               | subscribe     |
| perception/materials      | perception_materials | MaterialEstimate             | pub/sub       |
| health/<node>             | health(node)         | Health                       | pub/sub       |
| health/*                  | health_all           | (every node)                 | subscribe     |
| perception/workers/<name>/<role>/<backend>/<capacity> | worker_token(...) | (none) | liveliness |
| perception/workers/**     | workers              | (every worker)               | liveliness    |

Fleet keys live under ``<prefix>/fleet/`` (shared by every robot, not under
one robot's root): ``fleet/evidence/<robot>`` (``fleet_evidence``, a robot's
slip evidence, service.fleet.wire), ``fleet/evidence/*``
(``fleet_evidence_all``) and ``fleet/table`` (``fleet_table``, the fleet
node's queryable).

A worker's liveliness token carries what the pool client needs in its key
(Zenoh tokens have no payload): ``<role>`` is ``segment`` or ``recognize``,
``<backend>`` e.g. ``sam3-onnx``, ``<capacity>`` its max requests in flight.
:func:`parse_worker_token` reads it back. ``worker(name)`` is the prefix of
worker ``name``'s token.

Map streams: ``map/<layer>`` carries the full grid at a low rate (default
1 Hz; its publisher caches the last one for late joiners, who subscribe with
history), ``map/<layer>/window`` the changed window of every update in
between. Subscribe to ``map/<layer>/**`` for both and apply them with
:class:`schemas.windows.GridAssembler`.

Names (robot, node, worker) are single key chunks: non-empty, without ``/``
or the characters Zenoh gives a meaning (``*``, ``$``, ``#``, ``?``), and not
starting with ``@`` (Zenoh's verbatim chunks, e.g. ``@ros2_lv``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

__all__ = ["WORKER_ROLES", "Keys", "WorkerToken", "parse_worker_token", "validate_chunk"]

_FORBIDDEN: Final = frozenset("/*$#?")
WORKER_ROLES: Final = ("segment", "recognize")


def validate_chunk(what: str, name: str) -> str:
    """Return ``name`` if it can be one chunk of a concrete key; else raise ValueError naming it."""
    if not isinstance(name, str):
        msg = f"{what} must be a str, got {type(name).__name__}"
        raise TypeError(msg)
    bad = sorted(set(name) & _FORBIDDEN)
    why = None
    if not name:
        why = "is empty"
    elif bad:
        why = "contains " + " ".join(repr(c) for c in bad)
    elif name.startswith("@"):
        why = "starts with '@'"
    elif name != name.strip():
        why = "has leading/trailing whitespace"
    if why is not None:
        msg = f"{what} {name!r} {why}: it must be a single Zenoh key chunk"
        raise ValueError(msg)
    return name


@dataclass(frozen=True, kw_only=True, slots=True)
class Keys:
    """The keys of one robot's travmap (see the module docstring for the table).

    ``prefix`` may have several chunks (``"fleet/travmap"``); ``robot`` is one chunk.
    """

    robot: str = "robot"
    prefix: str = "travmap"

    def __post_init__(self) -> None:
        validate_chunk("Keys.robot", self.robot)
        if not isinstance(self.prefix, str):
            msg = f"Keys.prefix must be a str, got {type(self.prefix).__name__}"
            raise TypeError(msg)
        for chunk in self.prefix.split("/"):
            validate_chunk(f"Keys.prefix {self.prefix!r}: chunk", chunk)

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.robot}"

    # sensors
    @property
    def lidar(self) -> str:
        return f"{self.root}/sensors/lidar"

    @property
    def camera_color(self) -> str:
        return f"{self.root}/sensors/camera/color"

    @property
    def camera_depth(self) -> str:
        return f"{self.root}/sensors/camera/depth"

    @property
    def camera_info(self) -> str:
        return f"{self.root}/sensors/camera/info"

    @property
    def odom(self) -> str:
        """Wheel odometry's twist (schemas.Twist, base frame): what the wheels say."""
        return f"{self.root}/sensors/odom"

    @property
    def cmd_vel(self) -> str:
        """The commanded velocity (schemas.Twist, base frame)."""
        return f"{self.root}/sensors/cmd_vel"

    @property
    def tf(self) -> str:
        return f"{self.root}/tf"

    @property
    def tf_static(self) -> str:
        """Fixed transforms (sensor mounts), as ROS's /tf_static: kept as the latest value."""
        return f"{self.root}/tf_static"

    # map
    @property
    def map_traversability(self) -> str:
        return f"{self.root}/map/traversability"

    @property
    def map_slope(self) -> str:
        return f"{self.root}/map/slope"

    @property
    def map_friction(self) -> str:
        return f"{self.root}/map/friction"

    @property
    def map_confidence(self) -> str:
        return f"{self.root}/map/confidence"

    @staticmethod
    def window(map_key: str) -> str:
        """The GridWindow messages of the map stream ``map_key`` (e.g. ``map_traversability``)."""
        return f"{map_key}/window"

    @staticmethod
    def stream(map_key: str) -> str:
        """Key expression of a map stream's full grids and windows together."""
        return f"{map_key}/**"

    @property
    def map_explain(self) -> str:
        """Queryable: ``CellQuery`` in, ``CellExplanationMsg`` out."""
        return f"{self.root}/map/explain"

    @property
    def map_plan(self) -> str:
        """Queryable: a JSON plan request (start, goal, options) in, a JSON plan out
        (``service.pipelines.planning``)."""
        return f"{self.root}/map/plan"

    # perception
    @property
    def perception_segment(self) -> str:
        """Queryable served by segmentation workers: ``SegmentationRequest`` -> ``Result``."""
        return f"{self.root}/perception/segment"

    @property
    def perception_materials(self) -> str:
        return f"{self.root}/perception/materials"

    def worker(self, name: str) -> str:
        """Prefix of the liveliness token of perception worker ``name``."""
        return f"{self.root}/perception/workers/{validate_chunk('worker name', name)}"

    def worker_token(self, name: str, role: str, backend: str, capacity: int) -> str:
        """The liveliness token of a worker: its name, role, backend and capacity in the key."""
        if role not in WORKER_ROLES:
            msg = f"worker role must be one of {list(WORKER_ROLES)}, got {role!r}"
            raise ValueError(msg)
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            msg = f"worker capacity must be an int >= 1, got {capacity!r}"
            raise ValueError(msg)
        return f"{self.worker(name)}/{role}/{validate_chunk('worker backend', backend)}/{capacity}"

    @property
    def workers(self) -> str:
        """Key expression matching every worker's liveliness token."""
        return f"{self.root}/perception/workers/**"

    def segment_worker(self, name: str) -> str:
        """Queryable of segmentation worker ``name`` (the pool client picks the worker)."""
        return f"{self.root}/perception/segment/{validate_chunk('worker name', name)}"

    def recognize_worker(self, name: str) -> str:
        """Queryable of recognize (VLM) worker ``name``."""
        return f"{self.root}/perception/recognize/{validate_chunk('worker name', name)}"

    def worker_load(self, name: str) -> str:
        """Where worker ``name`` publishes its load (a Health: in_flight, capacity)."""
        return f"{self.root}/perception/load/{validate_chunk('worker name', name)}"

    @property
    def worker_loads(self) -> str:
        """Key expression matching every worker's load."""
        return f"{self.root}/perception/load/*"

    # health
    def health(self, node: str) -> str:
        return f"{self.root}/health/{validate_chunk('node name', node)}"

    @property
    def health_all(self) -> str:
        """Key expression matching every node's health reports."""
        return f"{self.root}/health/*"

    # fleet: shared by every robot under the prefix, not one robot's root
    @property
    def fleet_evidence(self) -> str:
        """This robot's slip evidence per material (service.fleet.wire), for the fleet."""
        return f"{self.prefix}/fleet/evidence/{self.robot}"

    @property
    def fleet_evidence_all(self) -> str:
        """Key expression matching every robot's evidence."""
        return f"{self.prefix}/fleet/evidence/*"

    @property
    def fleet_table(self) -> str:
        """The fleet node's queryable: every robot's evidence it keeps."""
        return f"{self.prefix}/fleet/table"

    def all_keys(self) -> dict[str, str]:
        """Every concrete, fixed key by property name (for docs, the README and tests)."""
        names = (
            "lidar",
            "camera_color",
            "camera_depth",
            "camera_info",
            "odom",
            "cmd_vel",
            "tf",
            "tf_static",
            "map_traversability",
            "map_slope",
            "map_friction",
            "map_confidence",
            "map_explain",
            "map_plan",
            "perception_segment",
            "perception_materials",
        )
        return {n: getattr(self, n) for n in names}


@dataclass(frozen=True, kw_only=True, slots=True)
class WorkerToken:
    """What a worker's liveliness token says about it."""

    name: str
    role: str
    backend: str
    capacity: int


def parse_worker_token(keys: Keys, key: str) -> WorkerToken | None:
    """The worker a token key describes, or None if ``key`` is not a well-formed token."""
    prefix = f"{keys.root}/perception/workers/"
    if not key.startswith(prefix):
        return None
    parts = key[len(prefix) :].split("/")
    if len(parts) != 4 or parts[1] not in WORKER_ROLES or not parts[3].isdigit():
        return None
    name, role, backend, cap = parts
    if int(cap) < 1:
        return None
    return WorkerToken(name=name, role=role, backend=backend, capacity=int(cap))
