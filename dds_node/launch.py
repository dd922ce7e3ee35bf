"""Launch files of the virtual depth camera (DESIGN section 8), loaded into typed, validated, frozen dataclasses.

```yaml
sensor: ../configs/sensors/kinect_v1.yaml     # relative to this file; optional with model: (then it must agree)
model: ../out/trained.onnx                    # optional: a dds train checkpoint or a dds export ONNX file
scene: ../configs/scenes/tabletop.yaml
fps: 5.0                                      # > 0; not given with a poses_file trajectory (its stamps set the pace)
backend: torch                                # torch | onnxruntime
seed: 0                                       # noise seed
namespace: /camera
max_frames: 100                               # optional: stop by itself after this many frames
status_period_s: 1.0                          # how often the achieved rate is measured and published
trajectory: {kind: orbit, centre_m: [0.0, 0.3, 1.4], radius_m: 1.4, height_m: 0.3, period_s: 20.0, arc_deg: 60.0}
#   or {kind: static, translation: [0, 0, 0], rotation_rpy_deg: [0, 0, 0]}
#   or {kind: poses_file, path: poses/sweep.csv, speed: 1.0, loop: true}
outputs:
  ir: true                                    # ir/image_raw
  pointcloud: false                           # depth/points
  tf: true                                    # /tf scene -> camera_link each frame
  world_z_up: true                            # /tf_static world (z up, REP 103) -> scene (y down); false: world = scene
  zenoh: {enabled: true, endpoint: tcp/127.0.0.1:7448, allow_remote: false}
  ros2: {enabled: true, domain_id: 0, peers: [127.0.0.1], allow_remote: false}   # ROS 2 over DDS (Cyclone DDS)
  mcap: {enabled: true, path: ../out/demo.mcap, overwrite: false, chunk_size_bytes: 1048576, flush_period_s: 1.0,
         compression: zstd, max_bytes: 1000000000, max_duration_s: 3600}   # limits optional: the file is finished
                                                                          # (and the recording stops) at either
  foxglove: {enabled: false, host: 127.0.0.1, port: 8765, allow_remote: false, backlog_messages: 8}
```
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass, field
from pathlib import Path

from dds_model.base.errors import ConfigError, brief
from dds_model.base.yaml_reader import read_yaml
from dds_model.config import MAX_ANGLE_DEG, MAX_EXTENT_M, SceneConfig, SensorConfig, load_scene, load_sensor
from dds_node.fields import Fields
from dds_node.transport import DEFAULT_ZENOH_PORT
from export.model_file import Model, check_sensor_agrees, load_model

BACKENDS = ("torch", "onnxruntime")
TRAJECTORY_KINDS = ("static", "orbit", "poses_file")
MCAP_COMPRESSIONS = ("zstd", "lz4", "none")
ZENOH_PROTOCOLS = ("tcp", "udp")
MAX_DOMAIN_ID = 232  # the largest ROS_DOMAIN_ID whose RTPS ports (7400 + 250 d + ...) fit in 16 bits
MAX_PEERS = 64
DEFAULT_FOXGLOVE_PORT = 8765  # Foxglove's default WebSocket port
LOOPBACK_HOST = "127.0.0.1"
# Bounds of the launch file's rates and times (a fps of 1e-12 makes a frame period no int64 of ns holds).
MIN_FPS, MAX_FPS = 1e-3, 1000.0
MIN_SPEED, MAX_SPEED = 1e-3, 1e3  # poses_file playback speed
MAX_PERIOD_S = 1e7  # any period or duration, seconds (about 4 months)
MIN_MCAP_BYTES = 64 * 1024  # outputs.mcap.max_bytes: room for the schemas, channels and a frame or two
MAX_CHUNK_BYTES = 1 << 30
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_HOST_RE = re.compile(r"^(\[[0-9a-fA-F:]+\]|[0-9a-fA-F:.]+|[A-Za-z0-9]([A-Za-z0-9.-]{0,252}))$")
_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z]+)/(?P<host>\[[0-9a-fA-F:]+\]|[^:/\[\]]+):(?P<port>[0-9]+)$")


@dataclass(frozen=True)
class StaticTrajectory:
    """A camera that does not move. Pose: camera optical frame to world."""

    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)  # metres
    rotation_rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # roll, pitch, yaw; R = Rz Ry Rx


@dataclass(frozen=True)
class OrbitTrajectory:
    """A camera on a horizontal circle around ``centre_m``, always looking at it (world "up" is -y, DESIGN 4).

    At angle 0 the camera sits at centre + (0, -height, -radius), looking along +z; the angle grows towards +x.
    With ``arc_deg`` < 360 the camera swings back and forth over +-arc/2 (sinusoidally) instead of circling.
    """

    centre_m: tuple[float, float, float]  # the point looked at, metres
    radius_m: float  # horizontal distance to the centre, > 0
    height_m: float  # camera height above the centre (along -y), metres
    period_s: float  # one revolution (or one full swing), > 0
    arc_deg: float = 360.0  # 360: full circles; less: a swing over +-arc/2
    start_deg: float = 0.0  # angle at t = 0


@dataclass(frozen=True)
class PosesFileTrajectory:
    """Poses and stamps read from a capture folder's ``frames.csv`` (DESIGN 4), played at their own stamps."""

    path: str  # the frames.csv (absolute)
    speed: float = 1.0  # playback speed: 2.0 plays twice as fast
    loop: bool = True  # start again after the last pose (stamps keep increasing)


Trajectory = StaticTrajectory | OrbitTrajectory | PosesFileTrajectory


@dataclass(frozen=True)
class ZenohOutput:
    """Live publishing over Zenoh: the node listens on ``endpoint``; clients connect to it."""

    enabled: bool = True
    endpoint: str = f"tcp/{LOOPBACK_HOST}:{DEFAULT_ZENOH_PORT}"  # PROTO/HOST:PORT, loopback unless allow_remote
    allow_remote: bool = False  # allow a non-loopback endpoint


@dataclass(frozen=True)
class Ros2Output:
    """Live publishing to ROS 2 over DDS (Cyclone DDS): rt/<topic>, ROS 2 type names and QoS; off unless asked."""

    enabled: bool = False
    domain_id: int = 0  # ROS_DOMAIN_ID, 0 .. 232
    peers: tuple[str, ...] = (LOOPBACK_HOST,)  # hosts discovery is sent to (unicast; multicast stays off)
    allow_remote: bool = False  # allow non-loopback peers, and the machine's network interface instead of loopback


@dataclass(frozen=True)
class McapOutput:
    """Recording to one MCAP file with the ``ros2`` profile (ros2msg schemas, CDR messages)."""

    enabled: bool = False
    path: str | None = None  # the .mcap file (absolute once loaded)
    overwrite: bool = False  # replace an existing file instead of refusing to start
    chunk_size_bytes: int = 1024 * 1024  # a chunk is written once it holds this much (before compression)
    flush_period_s: float = 1.0  # ... or once it is this old: bounds what a SIGKILL loses
    compression: str = "zstd"  # zstd | lz4 | none
    max_bytes: int | None = None  # finish the file (and stop recording) before it would grow past this many bytes
    max_duration_s: float | None = None  # ... or once it spans this many seconds of stamps


@dataclass(frozen=True)
class FoxgloveOutput:
    """Live viewing through the Foxglove WebSocket server (off unless asked)."""

    enabled: bool = False
    host: str = LOOPBACK_HOST  # bind address, loopback unless allow_remote
    port: int = DEFAULT_FOXGLOVE_PORT
    allow_remote: bool = False
    backlog_messages: int = 8  # per-client outgoing buffer; the oldest message is dropped for a slow viewer


@dataclass(frozen=True)
class Outputs:
    """What is published, and where."""

    zenoh: ZenohOutput = field(default_factory=ZenohOutput)
    ros2: Ros2Output = field(default_factory=Ros2Output)
    mcap: McapOutput = field(default_factory=McapOutput)
    foxglove: FoxgloveOutput = field(default_factory=FoxgloveOutput)
    ir: bool = True  # publish ir/image_raw
    pointcloud: bool = False  # publish depth/points
    tf: bool = True  # publish /tf (scene -> camera_link) every frame
    world_z_up: bool = True  # REP 103 world (z up) above the scene's y-down frame; False: world is the scene's frame


@dataclass(frozen=True)
class LaunchConfig:
    """A launch file, validated, with its sensor and scene loaded."""

    sensor: SensorConfig
    scene: SceneConfig
    trajectory: Trajectory
    fps: float | None  # frames per second; None with a poses_file trajectory
    backend: str = "torch"  # torch | onnxruntime
    seed: int = 0  # noise seed
    namespace: str = "/camera"  # topic namespace
    max_frames: int | None = None  # stop after this many frames (None: until SIGINT / SIGTERM)
    status_period_s: float = 1.0  # window of the achieved-rate measurement and its report
    outputs: Outputs = field(default_factory=Outputs)
    source: str = ""  # the launch file
    model: Model | None = None  # a trained model (its sensor is ``sensor``), or None for the sensor's nominal one


def is_loopback(host: str) -> bool:
    """True for localhost, 127.0.0.0/8 and ::1."""
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _parse_endpoint(f: Fields, key: str, allow_remote: bool) -> str:
    ep = f.string(key, ZenohOutput.endpoint)
    m = _ENDPOINT_RE.match(ep)
    if m is None or m["proto"] not in ZENOH_PROTOCOLS or not 1 <= int(m["port"]) <= 65535:
        raise f.error(key, f"expected PROTO/HOST:PORT with PROTO one of {', '.join(ZENOH_PROTOCOLS)} and a port in "
                           f"1..65535, got {brief(ep)}")  # fmt: skip
    if not allow_remote and not is_loopback(m["host"]):
        raise f.error(key, f"{m['host']} is not a loopback address; set allow_remote: true to publish beyond this host")
    return ep


def _parse_ros2(f: Fields) -> Ros2Output:
    allow = f.boolean("allow_remote", False)
    peers = f.raw("peers", [LOOPBACK_HOST])
    if not isinstance(peers, list) or not 1 <= len(peers) <= MAX_PEERS:
        raise f.error("peers", f"expected a list of 1 to {MAX_PEERS} hosts, got {brief(peers)}")
    for i, host in enumerate(peers):
        if not isinstance(host, str) or not _HOST_RE.match(host):
            raise f.error(f"peers[{i}]", f"expected an IP address or a host name, got {brief(host)}")
        if not allow and not is_loopback(host):
            raise f.error(f"peers[{i}]", f"{host} is not a loopback address; set allow_remote: true to discover beyond "
                                         "this host")  # fmt: skip
    out = Ros2Output(
        enabled=f.boolean("enabled", True),
        domain_id=f.number("domain_id", 0, lo=0, hi=MAX_DOMAIN_ID, integer=True),
        peers=tuple(peers),
        allow_remote=allow,
    )
    f.done()
    return out


def _parse_trajectory(f: Fields, base_dir: Path) -> Trajectory:
    kind = f.string("kind", choices=TRAJECTORY_KINDS)
    if kind == "static":
        traj = StaticTrajectory(
            translation=f.vector("translation", 3, (0.0, 0.0, 0.0), bound=MAX_EXTENT_M),
            rotation_rpy_deg=f.vector("rotation_rpy_deg", 3, (0.0, 0.0, 0.0), bound=MAX_ANGLE_DEG),
        )
    elif kind == "orbit":
        traj = OrbitTrajectory(
            centre_m=f.vector("centre_m", 3, bound=MAX_EXTENT_M),
            radius_m=f.number("radius_m", lo=0.0, lo_open=True, hi=MAX_EXTENT_M),
            height_m=f.number("height_m", 0.0, lo=-MAX_EXTENT_M, hi=MAX_EXTENT_M),
            period_s=f.number("period_s", lo=1.0 / MAX_FPS, hi=MAX_PERIOD_S),
            arc_deg=f.number("arc_deg", 360.0, lo=0.0, hi=360.0, lo_open=True),
            start_deg=f.number("start_deg", 0.0, lo=-MAX_ANGLE_DEG, hi=MAX_ANGLE_DEG),
        )
    else:
        path = f.path_value("path", base_dir)
        if path.is_dir():
            path = path / "frames.csv"
        if not path.is_file():
            raise f.error("path", f"file not found: {path}")
        traj = PosesFileTrajectory(
            path=str(path), speed=f.number("speed", 1.0, lo=MIN_SPEED, hi=MAX_SPEED), loop=f.boolean("loop", True)
        )
    f.done()
    return traj


def _parse_outputs(f: Fields | None, base_dir: Path) -> Outputs:
    if f is None:
        return Outputs()
    zenoh = ZenohOutput()
    if (zf := f.sub("zenoh")) is not None:
        allow = zf.boolean("allow_remote", False)
        zenoh = ZenohOutput(enabled=zf.boolean("enabled", True), endpoint=_parse_endpoint(zf, "endpoint", allow),
                            allow_remote=allow)  # fmt: skip
        zf.done()
    ros2 = Ros2Output() if (rf := f.sub("ros2")) is None else _parse_ros2(rf)
    mcap = McapOutput()
    if (mf := f.sub("mcap")) is not None:
        enabled = mf.boolean("enabled", True)
        path = mf.path_value("path", base_dir) if enabled else mf.path_value("path", base_dir, None)
        overwrite = mf.boolean("overwrite", False)
        if enabled and path.exists() and not overwrite:
            raise mf.error("path", f"{path} already exists (set overwrite: true to replace it)")
        mcap = McapOutput(
            enabled=enabled,
            path=None if path is None else str(path),
            overwrite=overwrite,
            chunk_size_bytes=mf.number(
                "chunk_size_bytes", McapOutput.chunk_size_bytes, lo=1, hi=MAX_CHUNK_BYTES, integer=True
            ),
            flush_period_s=mf.number("flush_period_s", McapOutput.flush_period_s, lo=0.0, lo_open=True, hi=3600.0),
            compression=mf.string("compression", "zstd", MCAP_COMPRESSIONS),
            max_bytes=mf.number("max_bytes", None, lo=MIN_MCAP_BYTES, hi=2**62, integer=True),
            max_duration_s=mf.number("max_duration_s", None, lo=0.0, lo_open=True, hi=MAX_PERIOD_S),
        )
        mf.done()
    fox = FoxgloveOutput()
    if (ff := f.sub("foxglove")) is not None:
        allow = ff.boolean("allow_remote", False)
        host = ff.string("host", LOOPBACK_HOST)
        if not allow and not is_loopback(host):
            raise ff.error(
                "host", f"{host} is not a loopback address; set allow_remote: true to serve beyond this host"
            )
        fox = FoxgloveOutput(
            enabled=ff.boolean("enabled", True),
            host=host,
            port=ff.number("port", DEFAULT_FOXGLOVE_PORT, lo=1, hi=65535, integer=True),
            allow_remote=allow,
            backlog_messages=ff.number(
                "backlog_messages", FoxgloveOutput.backlog_messages, lo=1, hi=100_000, integer=True
            ),
        )
        ff.done()
    out = Outputs(zenoh=zenoh, ros2=ros2, mcap=mcap, foxglove=fox, ir=f.boolean("ir", True),
                  pointcloud=f.boolean("pointcloud", False), tf=f.boolean("tf", True),
                  world_z_up=f.boolean("world_z_up", True))  # fmt: skip
    f.done()
    return out


def _parse_namespace(f: Fields) -> str:
    ns = f.string("namespace", "/camera")
    parts = ns.strip("/").split("/") if ns.strip("/") else []
    if not ns.startswith("/") or not all(_NAME_RE.match(p) for p in parts):
        raise f.error("namespace", f"expected an absolute ROS name like /camera or /robot/front, got {brief(ns)}")
    return "/" + "/".join(parts)


def parse_launch(data, source: Path | str, base_dir: Path | None = None) -> LaunchConfig:
    """Validate a launch mapping (as read from YAML), loading its sensor and scene files.

    Raises:
        ConfigError: naming the launch file (or the sensor or scene file) and the offending field.
    """
    source = Path(source)
    base_dir = base_dir or source.parent
    f = Fields(data, source)
    model_path = f.path_value("model", base_dir, None, must_exist="file") if f.has("model") else None
    if model_path is None or f.has("sensor"):
        sensor_path = f.path_value("sensor", base_dir, must_exist="file")
    else:
        sensor_path = None
    scene_path = f.path_value("scene", base_dir, must_exist="file")
    tf = f.sub("trajectory", required=True)
    trajectory = _parse_trajectory(tf, base_dir)
    if isinstance(trajectory, PosesFileTrajectory):
        if f.has("fps") and f.data["fps"] is not None:
            raise f.error("fps", "not used with a poses_file trajectory (its stamps set the pace); remove it")
        f.used.add("fps")
        fps = None
    else:
        fps = f.number("fps", lo=MIN_FPS, hi=MAX_FPS)
    backend = f.string("backend", "torch", BACKENDS)
    seed = f.number("seed", 0, lo=0, hi=2**63 - 1, integer=True)
    namespace = _parse_namespace(f)
    max_frames = f.number("max_frames", None, lo=1, hi=2**62, integer=True)
    status_period = f.number("status_period_s", 1.0, lo=0.0, lo_open=True, hi=3600.0)
    outputs = _parse_outputs(f.sub("outputs"), base_dir)
    f.done()
    if not (outputs.zenoh.enabled or outputs.ros2.enabled or outputs.mcap.enabled or outputs.foxglove.enabled):
        raise ConfigError(source, "outputs", "every output is disabled; enable zenoh, ros2, mcap or foxglove")
    model = None if model_path is None else load_model(model_path)
    if model is None:
        sensor = load_sensor(sensor_path)
    else:
        sensor = model.sensor if sensor_path is None else check_sensor_agrees(model, sensor_path)
    return LaunchConfig(
        sensor=sensor,
        model=model,
        scene=load_scene(scene_path),
        trajectory=trajectory,
        fps=fps,
        backend=backend,
        seed=seed,
        namespace=namespace,
        max_frames=max_frames,
        status_period_s=status_period,
        outputs=outputs,
        source=str(source),
    )


def load_launch(path: str | Path) -> LaunchConfig:
    """Load and validate a launch file. Raises ConfigError naming the file and the field."""
    path = Path(path)
    return parse_launch(read_yaml(path), path, path.parent)
