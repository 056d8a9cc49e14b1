"""Runs of the real orchestrator on the virtual clock, many configurations per rendered stream.

How a run works (the same code as ``travmap serve``, on another clock):

1. A :class:`~service.experiment.clock.VirtualClockLoop` runs everything.
2. Each run gets a :class:`~service.pipelines.orchestrator.Orchestrator` — the one
   ``travmap serve`` runs — on its own :class:`~service.experiment.membus.MemoryBus`,
   with ``clock`` = epoch + loop time, an in-process simulated VLM
   (3-6 s of loop time per answer) and segmenter (0.15 s), seeded by the
   run's seed (:mod:`service.experiment.perception`).
3. One player renders the arena's sensor events once (the simulator of
   ``travmap demo``), and at each event's time — ``t_sim / rate`` seconds of
   loop time — puts the same encoded messages the sim node publishes
   (``tf`` then the LiDAR scan or the camera's info/colour/depth) on every
   run's bus. Stamps are epoch + ``t_sim``, as the sim node's are.
4. After the last event and one more second (the demo's wait for the last
   grids) every orchestrator is stopped, and its final published
   ``map/traversability``, ``map/slope`` and ``map/friction`` are scored.

All runs of a group share one rate (their loop-time schedules must agree);
the sensor stream is the same for every trial (the paper ran its trials on
one ROS bag), and the trial's seed varies the simulated perception's
noise, names and latency.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Literal, cast

import numpy as np

from schemas.codec import decode, encode, publish_time
from schemas.messages import CameraInfo, DepthImage, GridMap, Image, PointCloud, Transform
from service.experiment.clock import run_virtual
from service.experiment.membus import MemoryBus
from service.experiment.perception import SimRecognizer, TimedSegmenter
from service.experiment.score import score_maps
from service.pipelines.orchestrator import Orchestrator
from service.runtime.bus import Bus
from service.runtime.config import ServiceConfig
from service.runtime.keys import Keys
from service.sim_node import (
    FRAME_BASE,
    FRAME_CAMERA,
    FRAME_LIDAR,
    FRAME_MAP,
    ODOM_HZ,
    material_table,
    odom_messages,
)
from workers.sim.frames import FrameRegistry
from workers.sim.scene import Scene, load_scene
from workers.sim.segmenter import SimSegmenter, registry_label_source
from workers.sim.sensors import CameraConfig, LidarConfig
from workers.sim.simulator import CameraFrame, LidarScan, OdomSample, Simulator
from workers.sim.vlm_server import VLMBias, VLMSimServer, parse_vlm_bias

if TYPE_CHECKING:
    from workers.planning import PlanParams

__all__ = [
    "EPOCH_NS",
    "RunSpec",
    "StreamSpec",
    "Variant",
    "decision_params",
    "run_group",
    "run_group_async",
]

log = logging.getLogger(__name__)

EPOCH_NS = 1_700_000_000_000_000_000
"""Stamp of simulated time 0, ns (fixed, so runs are reproducible)."""

Mode = Literal["paper", "improved"]
Continuity = Literal["canonical", "paper", "off"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Variant:
    """One pipeline configuration of an experiment.

    name: label used in results and file names. mode: ``service.mode``.
    continuity: ``cache.continuity``. interpolation: ``trav.interpolation``.
    rate: playback speed of the sensor stream (0.17: the paper's slowed run).
    assume_mu: improved mode costs slope-only cells with ``trav.mu_assumed``
    (marked ``assumed``); False leaves them to interpolation, as paper mode does.
    mu_noise: the simulated VLM's mu noise for this variant (None: the stream's);
    0 is perfect perception: the true friction given to the same pipeline.
    learning: ``learning.enabled``: learn mu from the wheel odometry a traction
    scene publishes (False: the VLM's mu, unchanged).
    """

    name: str
    mode: Mode
    continuity: Continuity
    interpolation: bool = True
    rate: float = 1.0
    assume_mu: bool = True
    mu_noise: float | None = None
    learning: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and self.rate > 0):
            msg = f"rate must be > 0, got {self.rate}"
            raise ValueError(msg)

    def config(self, base: ServiceConfig | None = None) -> ServiceConfig:
        """The service configuration of this variant (defaults otherwise)."""
        return (base or ServiceConfig()).replace(
            service={"mode": self.mode},
            trav={"interpolation": self.interpolation}
            | ({} if self.assume_mu else {"mu_assumed": None}),
            cache={"continuity": self.continuity},
            learning={"enabled": self.learning},
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class RunSpec:
    """One trial of one variant."""

    variant: Variant
    seed: int
    #: The robot's name (``bus.robot``: its keys' root, its fleet reports' sender).
    robot: str = "robot"
    #: Runs that share a fleet name share their slip evidence (``learning.fleet``):
    #: each one's fleet reports reach the others' buses, as a router carries them.
    fleet: str | None = None
    #: Simulated seconds ``[start, end)`` in which this robot's wheels report
    #: odometry (None: the whole drive). Splits one drive's wheel evidence between
    #: the robots of a fleet, so none of it is counted twice.
    odom_s: tuple[float, float] | None = None

    @property
    def key(self) -> str:
        base = f"{self.variant.name}@{self.seed}"
        return base if self.robot == "robot" else f"{base}/{self.robot}"

    def config(self) -> ServiceConfig:
        """The variant's configuration, as this robot of its fleet."""
        return self.variant.config().replace(
            bus={"robot": self.robot}, learning={"fleet": self.fleet is not None}
        )

    def wheels_at(self, t_s: float) -> bool:
        """Whether this robot's wheels report at simulated time ``t_s``."""
        return self.odom_s is None or self.odom_s[0] <= t_s < self.odom_s[1]


@dataclass(frozen=True, slots=True, kw_only=True)
class StreamSpec:
    """The sensor stream and the simulated perception's fixed parameters.

    scene: scene file (None: the shipped paper arena). sensor_seed: seed of
    the sensors' noise (the same stream for every trial). camera, lidar:
    sensor overrides (None: the D455-like and OS1-128-like defaults).
    duration_s: simulated seconds to play (None: the whole path).
    vlm_latency_s: VLM answer time range, s. seg_latency_s: segmenter time, s.
    mu_noise: half-width of the VLM's uniform mu noise.
    decisions: also score decisions (found, safe, excess cost, cell confusion).
    vlm_bias: the simulated VLM's systematic errors (``--vlm-bias``: 'preset' or
    ``MATERIAL=DELTA,...``; None: unbiased). A scene whose trajectory has
    ``traction`` on also publishes wheel odometry and the command at 50 Hz.
    """

    scene: str | None = None
    sensor_seed: int = 0
    camera: CameraConfig | None = None
    lidar: LidarConfig | None = None
    duration_s: float | None = None
    vlm_latency_s: tuple[float, float] = (3.0, 6.0)
    seg_latency_s: float = 0.15
    mu_noise: float = 0.1
    #: Score each run's decisions too (planning on the map vs the physical truth,
    #: workers/decisions.py: 200 seeded pairs, 0.3 m footprint); ~1 s a run.
    decisions: bool = False
    vlm_bias: str | None = None

    def fingerprint(self) -> dict[str, Any]:
        """What a finished run must share with this stream to be reused (``--resume``)."""
        d = asdict(self)
        if d["vlm_bias"] is None:
            del d["vlm_bias"]  # the runs finished before it existed stay reusable
        d["vlm_latency_s"] = list(self.vlm_latency_s)
        for k in ("camera", "lidar"):
            if d[k] is not None:
                d[k] = {kk: list(vv) if isinstance(vv, tuple) else vv for kk, vv in d[k].items()}
        return d


@dataclass
class _Run:
    spec: RunSpec
    keys: Keys
    bus: MemoryBus
    orch: Orchestrator
    recognizer: SimRecognizer
    segmenter: TimedSegmenter
    task: asyncio.Task[None] | None = None
    stop: asyncio.Event = field(default_factory=asyncio.Event)


def _latest_grid(bus: MemoryBus, key: str) -> GridMap | None:
    s = bus.latest(key)
    return None if s is None else decode(s.payload, GridMap)


async def run_group_async(
    stream: StreamSpec,
    specs: list[RunSpec],
    *,
    progress: Callable[[float, float], None] | None = None,
    keep_layers: bool = False,
    observe: Callable[[RunSpec, Orchestrator, SimRecognizer, TimedSegmenter], None] | None = None,
    sample: Callable[[float, RunSpec, Orchestrator], None] | None = None,
) -> list[dict[str, Any]]:
    """Play ``stream`` once into one orchestrator per spec; score each at the end.

    Must run on a :class:`~service.experiment.clock.VirtualClockLoop` (see
    :func:`run_group`). All specs must share one rate. ``progress(t_sim,
    duration)`` is called about every 5 simulated seconds. Returns one dict
    per spec, in order: its key, variant, seed, metrics and counters (and,
    with ``keep_layers``, the aligned ``est``/``mu`` layers and both truths, ``gt``
    and ``gt_physical``, as arrays).
    ``observe`` sees each run's orchestrator and perception after the run (tests).
    ``sample(t_sim, spec, orchestrator)`` is called for every run once per simulated
    second, during the run (``travmap experiment learning``'s mu against time).
    """
    if not specs:
        return []
    rates = {s.variant.rate for s in specs}
    if len(rates) != 1:
        msg = f"a group's runs must share one rate, got {sorted(rates)}"
        raise ValueError(msg)
    rate = rates.pop()
    loop = asyncio.get_running_loop()
    scene: Scene = load_scene(stream.scene)
    # Odometry only where the drive slips (a traction scene): kinematic scenes'
    # streams, and so their published numbers, stay as they were.
    odom_hz = ODOM_HZ if scene.trajectory.traction else None
    sim = Simulator(
        scene, seed=stream.sensor_seed, camera=stream.camera, lidar=stream.lidar,
        odom_rate_hz=odom_hz,
    )  # fmt: skip
    end = sim.duration_s if stream.duration_s is None else min(stream.duration_s, sim.duration_s)
    table = material_table(scene)
    cam_hz = sim.camera_rate_hz or 10.0
    # Frames must outlive the slowest VLM answer on them (paper mode segments
    # the frame it asked about): latency in loop time, times frames per loop second.
    hi = stream.vlm_latency_s[1]
    registry = FrameRegistry(maxlen=int((hi + 10.0) * cam_hz * rate) + 16)
    for name in {s.fleet for s in specs} - {None}:
        robots = [s.robot for s in specs if s.fleet == name]
        if len(set(robots)) != len(robots):
            msg = f"the robots of fleet {name!r} need names of their own, got {robots}"
            raise ValueError(msg)

    def clock() -> float:
        return EPOCH_NS * 1e-9 + loop.time()

    runs: list[_Run] = []
    for spec in specs:
        cfg = spec.config()
        keys = Keys(robot=spec.robot)
        bus = MemoryBus()
        noise = stream.mu_noise if spec.variant.mu_noise is None else spec.variant.mu_noise
        bias: VLMBias | None = (
            None if stream.vlm_bias is None else parse_vlm_bias(stream.vlm_bias, seed=spec.seed)
        )
        server = VLMSimServer(
            registry, table, latency_s=stream.vlm_latency_s, mu_noise=noise, seed=spec.seed,
            bias=bias,
        )  # fmt: skip
        rec = SimRecognizer(server, mu_max=cfg.friction.mu_max)
        seg = TimedSegmenter(
            SimSegmenter(registry_label_source(registry), table, latency_s=0.0, seed=spec.seed),
            latency_s=stream.seg_latency_s,
            seed=spec.seed,
        )
        # The orchestrator is typed against the Zenoh bus; MemoryBus has the
        # part of its interface the orchestrator uses (see membus.py).
        orch = Orchestrator(cfg, cast(Bus, bus), keys, rec, seg, clock=clock)
        runs.append(_Run(spec, keys, bus, orch, rec, seg))
    for a in runs:  # a fleet's reports cross between its robots' buses
        for b in runs:
            if a is not b and a.spec.fleet is not None and a.spec.fleet == b.spec.fleet:
                a.bus.bridge(b.bus, a.keys.fleet_evidence_all)
    for r in runs:
        r.task = asyncio.create_task(r.orch.run(r.stop), name=f"orchestrator {r.spec.key}")

    def put(
        key: Callable[[Keys], str],
        payload: bytes,
        attachment: bytes | None = None,
        *,
        wheels_t: float | None = None,
    ) -> None:
        """Put on every run's bus under its own robot's key (odometry: only the runs
        whose wheels report at ``wheels_t``)."""
        for r in runs:
            if wheels_t is None or r.spec.wheels_at(wheels_t):
                r.bus.put(key(r.keys), payload, attachment=attachment)

    intr = sim.intrinsics
    K = np.array([[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1]], dtype=np.float64)

    def statics() -> None:
        for child, T in ((FRAME_LIDAR, sim.T_base_l), (FRAME_CAMERA, sim.T_base_c)):
            msg = Transform(stamp_ns=EPOCH_NS, parent=FRAME_BASE, child=child, matrix=T)
            put(lambda k: k.tf_static, encode(msg))

    wall0 = time.perf_counter()
    # Let every orchestrator warm its kernels and subscribe (loop time stands still meanwhile).
    await asyncio.sleep(1.0)
    t0 = loop.time()
    statics()
    last_status = -math.inf
    last_progress = last_sample = -math.inf
    for ev in sim.events(0.0, end):
        # Rendering took no loop time; now wait for the event's moment.
        await asyncio.sleep(max(0.0, t0 + ev.t / rate - loop.time()))
        for r in runs:
            if r.task is not None and r.task.done():
                r.task.result()  # a failed orchestrator fails the group, loudly
        stamp = EPOCH_NS + round(ev.t * 1e9)
        pose = Transform(
            stamp_ns=stamp, parent=FRAME_MAP, child=FRAME_BASE, matrix=sim.pose_at(ev.t)
        )
        put(lambda k: k.tf, encode(pose))
        if isinstance(ev, LidarScan):
            cloud = PointCloud(stamp_ns=stamp, frame=FRAME_LIDAR, xyz=ev.points_sensor, fields={})
            put(lambda k: k.lidar, encode(cloud), publish_time(time.time_ns()))
        elif isinstance(ev, CameraFrame):
            registry.register(stamp, ev.rgb, ev.labels)
            put(lambda k: k.camera_info, encode(CameraInfo(
                stamp_ns=stamp, frame=FRAME_CAMERA, width=intr.width, height=intr.height, K=K,
                distortion_model="none", D=np.zeros(0),
            )))  # fmt: skip
            put(lambda k: k.camera_color, encode(Image(
                stamp_ns=stamp, frame=FRAME_CAMERA, encoding="rgb8", data=ev.rgb, seq=ev.seq,
            )))  # fmt: skip
            put(lambda k: k.camera_depth, encode(DepthImage(
                stamp_ns=stamp, frame=FRAME_CAMERA, data=ev.depth, seq=ev.seq,
            )))  # fmt: skip
        elif isinstance(ev, OdomSample):
            odom, cmd = odom_messages(ev, stamp)
            put(lambda k: k.odom, encode(odom), wheels_t=ev.t)
            put(lambda k: k.cmd_vel, encode(cmd), wheels_t=ev.t)
        if ev.t - last_status >= 0.5:
            last_status = ev.t
            statics()
        if sample is not None and ev.t - last_sample >= 1.0:
            last_sample = ev.t
            for r in runs:
                sample(ev.t, r.spec, r.orch)
        if progress is not None and ev.t - last_progress >= 5.0:
            last_progress = ev.t
            progress(ev.t, end)
    # The demo waits one second for the last scans' grids before it stops the service.
    await asyncio.sleep(1.0)
    virtual_s = loop.time() - t0
    for r in runs:
        r.stop.set()
    await asyncio.gather(*(r.task for r in runs if r.task is not None))
    wall = time.perf_counter() - wall0
    if progress is not None:
        progress(end, end)
    out: list[dict[str, Any]] = []
    for r in runs:
        metrics, layers = score_maps(
            scene,
            _latest_grid(r.bus, r.keys.map_traversability),
            _latest_grid(r.bus, r.keys.map_slope),
            _latest_grid(r.bus, r.keys.map_friction),
        )
        if observe is not None:
            observe(r.spec, r.orch, r.recognizer, r.segmenter)
        st = r.orch.stats
        res: dict[str, Any] = {
            "key": r.spec.key,
            "variant": r.spec.variant.name,
            "seed": r.spec.seed,
            "mode": r.spec.variant.mode,
            "continuity": r.spec.variant.continuity,
            "interpolation": r.spec.variant.interpolation,
            "rate": rate,
            **metrics,
            "scans_lidar": st["scans"],
            "frames_camera": st["frames_camera"],
            "frames_segmented": st["frames_segmented"],
            "vlm_requests": st["vlm_requests"],
            "vlm_failures": st["vlm_failures"],
            "seg_failures": st["seg_failures"],
            "trav_updates": st["trav_updates"],
            "bad_messages": st["bad_messages"],
            "no_pose": st["no_pose"],
            "materials": len(r.orch.cache),
            "sim_s": round(end, 3),
            "virtual_s": round(virtual_s, 3),
            "group_wall_s": round(wall, 2),
            "group_runs": len(runs),
        }
        for k, v in list(res.items()):
            if isinstance(v, float):
                res[k] = round(v, 4)
        if stream.decisions:
            res.update(_decisions(layers, scene.resolution, seed=r.spec.seed))
        if keep_layers:
            res["layers"] = {k: layers[k] for k in ("est", "mu", "gt", "gt_physical")}
        out.append(res)
    return out


def decision_params() -> PlanParams:
    """The planner the decisions are scored with: defaults, the demo's 0.3 m footprint."""
    from workers.decisions import ROBOT_RADIUS_M
    from workers.planning import PlanParams

    return PlanParams(radius_m=ROBOT_RADIUS_M)


def _decisions(layers: dict[str, Any], resolution: float, *, seed: int) -> dict[str, Any]:
    """The run's decision metrics against the physical truth: flat (``dec_*``, in %) and whole."""
    from workers.decisions import decision_metrics

    m = decision_metrics(
        layers["est"], layers["gt_physical"], resolution, pairs=200, seed=seed,
        params=decision_params(),
    ).to_dict()  # fmt: skip
    cells = m["cells"]

    def pct(x: float | None) -> float | None:
        return None if x is None else round(100.0 * x, 3)

    return {
        "dec_found": pct(m["found_rate"]),
        "dec_safe": pct(m["safe_rate"]),
        "dec_excess_median": pct(m["excess_median"]),
        "dec_excess_p95": pct(m["excess_p95"]),
        "dec_false_safe": pct(cells.get("false_safe_rate")),
        "dec_false_lethal": pct(cells.get("false_lethal_rate")),
        "dec_false_safe_exposed": pct(m.get("false_safe_exposed_rate")),
        "decisions": m,
    }


def run_group(
    stream: StreamSpec,
    specs: list[RunSpec],
    *,
    progress: Callable[[float, float], None] | None = None,
    keep_layers: bool = False,
    observe: Callable[[RunSpec, Orchestrator, SimRecognizer, TimedSegmenter], None] | None = None,
    sample: Callable[[float, RunSpec, Orchestrator], None] | None = None,
) -> list[dict[str, Any]]:
    """:func:`run_group_async` on a fresh virtual-clock loop (blocks until done)."""
    return run_virtual(
        run_group_async(
            stream,
            specs,
            progress=progress,
            keep_layers=keep_layers,
            observe=observe,
            sample=sample,
        )
    )
