"""The simulated robot on the bus: sensors in real time, plus simulated perception.

One process plays the arena at ``rate`` times real time and publishes what a
real robot would: ``sensors/lidar``, ``sensors/camera/{color,depth,info}``
``tf`` (``map -> base_link`` at every sensor stamp) and ``tf_static`` (the
sensor mounts), and at ``odom_rate_hz`` (50 Hz) ``sensors/odom`` (the twist
the wheel speeds imply) and ``sensors/cmd_vel`` (the command), each with a
``tf`` at its stamp, as a robot's odometry publishes its transform. On a
scene whose trajectory has ``traction`` on, the robot slips (workers.sim.slip_path):
odometry, command and the true pose then differ as on a real robot.
Stamps are wall-clock ns at the start plus sim time; with
``loops`` the path is replayed from the same epoch, so at every new loop the
clock jumps back (as ``ros2 bag play --loop`` does).
Beside it, honest about being simulated, it serves the perception a real
deployment would reach over the network:

* the VLM simulator: OpenAI-compatible Chat Completions over HTTP on
  loopback, answering from the renderer's label images (3-6 s by default);
* a segmentation worker: :class:`workers.sim.segmenter.SimSegmenter` behind
  the ``perception/segment`` queryable, with a liveliness token — the same
  seam a SAM3 worker pool serves.

It publishes its progress on ``sim/status`` and exits when the path ends.
Run by ``travmap demo``; by hand: ``python -m service.sim_node --help``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
import time

import numpy as np

from schemas.codec import encode, publish_time
from schemas.messages import CameraInfo, DepthImage, Health, Image, PointCloud, Transform, Twist
from service.perception.backends import serve_sim_labels
from service.perception.worker import SegmentWorker
from service.runtime.bus import Bus, BusConfig
from service.runtime.keys import Keys
from workers.sim.frames import FrameRegistry, MaterialTable
from workers.sim.scene import Scene, load_scene
from workers.sim.segmenter import SimSegmenter, registry_label_source
from workers.sim.sensors import CameraConfig, LidarConfig
from workers.sim.simulator import CameraFrame, LidarScan, OdomSample, Simulator
from workers.sim.vlm_server import FaultPlan, VLMBias, VLMSimServer, parse_vlm_bias

__all__ = ["ODOM_HZ", "odom_messages", "run_sim_node", "seconds_range", "sim_status_key"]

log = logging.getLogger(__name__)

#: ``--small-sensors``: cheap to render and to integrate (the tests' sizes).
SMALL_CAMERA = CameraConfig(width=212, height=120, fx=107.0, fy=107.0, pitch_deg=25.0)
SMALL_LIDAR = LidarConfig(beams=32, columns=256)

FRAME_MAP, FRAME_BASE, FRAME_LIDAR, FRAME_CAMERA = "map", "base_link", "lidar", "camera_optical"
#: Wheel odometry and command rate, Hz (a differential drive's odometry runs at 20-100 Hz).
ODOM_HZ = 50.0


def odom_messages(ev: OdomSample, stamp_ns: int) -> tuple[Twist, Twist]:
    """``(sensors/odom, sensors/cmd_vel)`` of one odometry sample, base frame.

    The odometry twist is what the wheel speeds imply (nav_msgs/Odometry's
    twist in ``base_link``), the command what the drive was told
    (geometry_msgs/Twist); both x forward, yaw rate about z.
    """
    z3 = np.zeros(3)
    odom = Twist(
        stamp_ns=stamp_ns, frame=FRAME_BASE,
        linear=np.array([ev.v_wheel, 0.0, 0.0]), angular=np.array([0.0, 0.0, ev.w]),
    )  # fmt: skip
    cmd = Twist(
        stamp_ns=stamp_ns, frame=FRAME_BASE, linear=np.array([ev.v_cmd, 0.0, 0.0]),
        angular=z3 if ev.w == 0.0 else np.array([0.0, 0.0, ev.w]),
    )  # fmt: skip
    return odom, cmd


def sim_status_key(keys: Keys) -> str:
    return f"{keys.root}/sim/status"


def material_table(scene: Scene) -> MaterialTable:
    return MaterialTable(
        names=scene.material_names, friction=scene.frictions, aliases=scene.aliases
    )


async def run_sim_node(
    scene: Scene,
    bus_cfg: BusConfig,
    *,
    robot: str = "robot",
    rate: float = 1.0,
    duration_s: float | None = None,
    seed: int = 0,
    vlm_port: int = 0,
    vlm_latency_s: tuple[float, float] = (3.0, 6.0),
    seg_latency_s: float = 0.15,
    mu_noise: float = 0.1,
    start_delay_s: float = 0.5,
    ready: asyncio.Event | None = None,
    camera: CameraConfig | None = None,
    lidar: LidarConfig | None = None,
    vlm_faults: FaultPlan | None = None,
    segmenter: bool = True,
    loops: int = 1,
    epoch_ns: int | None = None,
    stop: asyncio.Event | None = None,
    vlm_bias: VLMBias | None = None,
    odom_rate_hz: float | None = ODOM_HZ,
) -> dict[str, int]:
    """Play the scene ``loops`` times (0: until ``stop``); returns counts of what was published.

    Every loop replays the same stamps, ``epoch_ns`` (default: the wall clock
    at the start) plus sim time, so the clock jumps back at each new loop, as
    on a bag loop or a simulator restart (``travmap soak``). ``stop`` ends the
    play between two events; the last status (``done``) still carries the counts.

    ``vlm_faults``: what the simulated VLM does wrong (fault drills).

    ``camera``/``lidar`` override the sensors (defaults: D455-like 848x480,
    OS1-128-like 128x1024); tests use small ones. ``segmenter=False`` leaves
    segmentation to worker processes (``travmap worker segment --backend sim``),
    which ask this node for each frame's labels on ``sim/labels``.
    ``odom_rate_hz``: ``sensors/odom`` and ``sensors/cmd_vel`` rate (None: none).
    """
    keys = Keys(robot=robot)
    sim = Simulator(scene, seed=seed, camera=camera, lidar=lidar, odom_rate_hz=odom_rate_hz)
    end = sim.duration_s if duration_s is None else min(duration_s, sim.duration_s)
    table = material_table(scene)
    # Long enough for the paper's pipeline: a frame is segmented only after the
    # VLM has answered on it (3-6 s, more under load), in sim time times rate.
    cam_hz = sim.camera_rate_hz or 10.0
    registry = FrameRegistry(maxlen=min(600, int(15.0 * cam_hz * rate) + 16))
    if loops < 0:
        msg = f"loops must be >= 0 (0: forever), got {loops}"
        raise ValueError(msg)
    # sim_ms: simulated time played, all loops (over wall time: the rate achieved).
    counts = {
        "scans": 0,
        "frames": 0,
        "odom": 0,
        "late": 0,
        "loops": 0,
        "loops_started": 0,
        "sim_ms": 0,
    }
    with VLMSimServer(
        registry,
        table,
        port=vlm_port,
        latency_s=vlm_latency_s,
        mu_noise=mu_noise,
        seed=seed,
        faults=vlm_faults,
        bias=vlm_bias,
    ) as vlm:
        log.info("VLM simulator at %s", vlm.url)
        async with Bus.open(bus_cfg) as bus:
            serve_sim_labels(bus, keys, registry)
            worker: SegmentWorker | None = None
            if segmenter:
                seg = SimSegmenter(
                    registry_label_source(registry), table, latency_s=seg_latency_s, seed=seed
                )
                worker = SegmentWorker(bus, keys, seg, name="sim-segmenter", max_in_flight=4)
                worker.start()
            pub = {
                "tf": bus.publisher(keys.tf, congestion="block"),
                "tf_static": bus.publisher(keys.tf_static, congestion="block"),
                "lidar": bus.publisher(keys.lidar, congestion="block"),
                "color": bus.publisher(keys.camera_color, congestion="drop"),
                "depth": bus.publisher(keys.camera_depth, congestion="drop"),
                "info": bus.publisher(keys.camera_info, congestion="block"),
                "status": bus.publisher(sim_status_key(keys), congestion="block"),
                "odom": bus.publisher(keys.odom, congestion="block"),
                "cmd_vel": bus.publisher(keys.cmd_vel, congestion="block"),
            }
            intr = sim.intrinsics
            K = np.array(
                [[intr.fx, 0, intr.cx], [0, intr.fy, intr.cy], [0, 0, 1]], dtype=np.float64
            )

            def statics() -> None:  # epoch: set below, before the first call
                for child, T in ((FRAME_LIDAR, sim.T_base_l), (FRAME_CAMERA, sim.T_base_c)):
                    pub["tf_static"].put(
                        encode(Transform(stamp_ns=epoch, parent=FRAME_BASE, child=child, matrix=T))
                    )

            def status(done: bool, t: float) -> None:
                msg = Health(
                    node="sim",
                    stamp_ns=time.time_ns(),
                    status="ok",
                    counters=dict(counts),
                    gauges={
                        "t": t,
                        "duration": end,
                        "rate": rate,
                        "done": float(done),
                        "loop": float(counts["loops"]),
                    },
                )
                pub["status"].put(encode(msg))

            # Stamps are wall-clock nanoseconds at the start plus sim time, as a robot's would be.
            epoch = time.time_ns() if epoch_ns is None else epoch_ns
            await asyncio.sleep(start_delay_s)  # let subscribers' declarations arrive
            if ready is not None:
                ready.set()
            stopped = stop.is_set if stop is not None else lambda: False
            played_ms = 0
            while (loops == 0 or counts["loops"] < loops) and not stopped():
                # A new loop restarts the stamps at epoch: the clock jumps back.
                counts["loops_started"] += 1
                statics()
                t0 = time.monotonic()
                last_status = -1.0
                events = sim.events(0.0, end)
                while True:
                    # Render in a thread (numpy releases the GIL) so the loop keeps
                    # answering segmentation queries while a frame is drawn.
                    ev = await asyncio.to_thread(next, events, None)
                    if ev is None or stopped():
                        break
                    target = t0 + ev.t / rate
                    delay = target - time.monotonic()
                    if delay < -0.1:
                        counts["late"] += 1
                    await asyncio.sleep(max(0.0, delay))
                    stamp = epoch + int(round(ev.t * 1e9))
                    counts["sim_ms"] = played_ms + int(ev.t * 1e3)
                    pose = Transform(
                        stamp_ns=stamp, parent=FRAME_MAP, child=FRAME_BASE, matrix=sim.pose_at(ev.t)
                    )
                    pub["tf"].put(encode(pose))
                    if isinstance(ev, LidarScan):
                        cloud = encode(
                            PointCloud(
                                stamp_ns=stamp, frame=FRAME_LIDAR, xyz=ev.points_sensor, fields={}
                            )
                        )
                        # The attachment says when it went out: latency is publish to publish.
                        pub["lidar"].put(cloud, attachment=publish_time(time.time_ns()))
                        counts["scans"] += 1
                    elif isinstance(ev, CameraFrame):
                        registry.register(stamp, ev.rgb, ev.labels)
                        pub["info"].put(encode(CameraInfo(
                            stamp_ns=stamp, frame=FRAME_CAMERA, width=intr.width,
                            height=intr.height, K=K, distortion_model="none", D=np.zeros(0),
                        )))  # fmt: skip
                        pub["color"].put(
                            encode(
                                Image(
                                    stamp_ns=stamp,
                                    frame=FRAME_CAMERA,
                                    encoding="rgb8",
                                    data=ev.rgb,
                                    seq=ev.seq,
                                )
                            )
                        )
                        pub["depth"].put(
                            encode(
                                DepthImage(
                                    stamp_ns=stamp, frame=FRAME_CAMERA, data=ev.depth, seq=ev.seq
                                )
                            )
                        )
                        counts["frames"] += 1
                    elif isinstance(ev, OdomSample):
                        odom, cmd = odom_messages(ev, stamp)
                        pub["odom"].put(encode(odom))
                        pub["cmd_vel"].put(encode(cmd))
                        counts["odom"] += 1
                    if ev.t - last_status >= 0.5:
                        last_status = ev.t
                        statics()
                        status(False, ev.t)
                played_ms = counts["sim_ms"]
                if ev is None:
                    counts["loops"] += 1  # played to the end
            status(True, end)
            await asyncio.sleep(0.2)
            if worker is not None:
                await worker.aclose()
            vs = vlm.stats()
            counts.update(vlm_requests=vs.requests, vlm_unmatched=vs.unmatched)
    return counts


def seconds_range(text: str) -> tuple[float, float]:
    """argparse type for ``LOW,HIGH`` seconds (or one value for both)."""
    try:
        parts = [float(p) for p in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or not 0 <= parts[0] <= parts[1]:
        msg = f"expected LOW,HIGH seconds with 0 <= LOW <= HIGH, got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return (parts[0], parts[1])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m service.sim_node", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--scene", help="scene file (default: the shipped paper-arena)")
    p.add_argument("--robot", default="robot")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed (1.0 = real time)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many sim seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--vlm-port", type=int, default=0, help="VLM simulator HTTP port on 127.0.0.1")
    p.add_argument(
        "--vlm-latency",
        type=seconds_range,
        default=(3.0, 6.0),
        help="LOW,HIGH s (paper: 3,6)",
    )
    p.add_argument(
        "--odom-rate",
        type=float,
        default=ODOM_HZ,
        metavar="HZ",
        help=f"sensors/odom and sensors/cmd_vel rate, Hz (default {ODOM_HZ:g}; 0: none)",
    )
    p.add_argument("--seg-latency", type=float, default=0.15, help="segmentation latency, s")
    p.add_argument(
        "--vlm-bias",
        metavar="SPEC",
        help="a biased VLM: MATERIAL=DELTA,... (e.g. snow=0.3,rubber=-0.2) or 'preset' "
        "(a real model's errors: slippery surfaces overrated up to 0.3, words' spread 0.1)",
    )
    p.add_argument(
        "--no-segmenter",
        action="store_true",
        help="serve no segmentation worker here (worker processes do; labels on sim/labels)",
    )
    p.add_argument(
        "--loops",
        type=int,
        default=1,
        metavar="N",
        help="play the path N times from the same stamps (the clock jumps back at each "
        "loop); 0: until stopped",
    )
    p.add_argument(
        "--small-sensors",
        action="store_true",
        help="a 212x120 camera and a 32x256 LiDAR (quick soaks and tests)",
    )
    p.add_argument("--start-delay", type=float, default=0.5, help="wait before the first frame, s")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--zenoh-mode", default="peer", choices=("peer", "client", "router"))
    p.add_argument("-v", "--verbose", action="store_true")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    if args.rate <= 0:
        print("sim_node: --rate must be > 0", file=sys.stderr)
        return 2
    if args.loops < 0:
        print("sim_node: --loops must be >= 0 (0: until stopped)", file=sys.stderr)
        return 2
    try:
        scene = load_scene(args.scene)
        bias = None if args.vlm_bias is None else parse_vlm_bias(args.vlm_bias, seed=args.seed)
    except (OSError, ValueError) as exc:
        print(f"sim_node: {exc}", file=sys.stderr)
        return 2
    cfg = BusConfig(
        mode=args.zenoh_mode, listen=tuple(args.zenoh_listen), connect=tuple(args.zenoh_connect)
    )

    async def play() -> dict[str, int]:
        # SIGINT/SIGTERM end the play with a last status (its counts), not a traceback;
        # handlers of our own, as a parent started in the background ignores SIGINT.
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        return await run_sim_node(
            scene,
            cfg,
            robot=args.robot,
            rate=args.rate,
            duration_s=args.duration,
            seed=args.seed,
            vlm_port=args.vlm_port,
            vlm_latency_s=args.vlm_latency,
            seg_latency_s=args.seg_latency,
            start_delay_s=args.start_delay,
            segmenter=not args.no_segmenter,
            loops=args.loops,
            vlm_bias=bias,
            odom_rate_hz=args.odom_rate if args.odom_rate > 0 else None,
            camera=SMALL_CAMERA if args.small_sensors else None,
            lidar=SMALL_LIDAR if args.small_sensors else None,
            stop=stop,
        )

    counts = asyncio.run(play())
    log.info("sim node done: %s", counts)
    return 0


if __name__ == "__main__":
    from service.runtime.children import watch_parent

    watch_parent()  # started by `travmap demo`/`soak`: end when that parent ends
    sys.exit(main())
