"""Launch files of the virtual depth camera (docs/node.md), loaded into typed, validated, frozen dataclasses.

Each key is described once, by the field that holds it (``dds_model.config.schema``): its default, unit, range and
doc drive the reading below and ``launch_key_table`` (the table of docs/node.md). The rules across keys (sensor or
model, fps or a poses_file, loopback unless allow_remote, at least one output) are written by hand in the parsers.

```yaml
sensor: ../configs/sensors/kinect_v1.yaml     # relative to this file
scene: ../configs/scenes/tabletop.yaml
fps: 5.0
trajectory: {kind: orbit, centre_m: [0.0, 0.3, 1.4], radius_m: 1.4, height_m: 0.3, period_s: 20.0, arc_deg: 60.0}
outputs:
  zenoh: {enabled: true, endpoint: tcp/127.0.0.1:7448}
  mcap: {path: ../out/demo.mcap}
```
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from pathlib import Path

from dds_export.model_file import Model, check_sensor_agrees, load_model
from dds_model.base.atomic import check_outputs
from dds_model.base.errors import ConfigError, brief
from dds_model.base.yaml_reader import read_yaml
from dds_model.config import MAX_ANGLE_DEG, MAX_EXTENT_M, SceneConfig, SensorConfig, load_scene, load_sensor
from dds_model.config.inputs import read_files
from dds_model.config.schema import (
    REQUIRED,
    boolean,
    integer,
    key_rows,
    number,
    read_field,
    read_settings,
    section,
    setting_of,
    string,
    strings,
    vector,
)
from dds_node.fields import Fields
from dds_node.wire import DEFAULT_ZENOH_PORT

BACKENDS = ("torch", "onnxruntime")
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
MAX_SEED = 2**63 - 1
MAX_COUNT = 2**62  # frames, bytes: beyond any run, still an int64
_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_HOST_RE = re.compile(r"^(\[[0-9a-fA-F:]+\]|[0-9a-fA-F:.]+|[A-Za-z0-9]([A-Za-z0-9.-]{0,252}))$")
_ENDPOINT_RE = re.compile(r"^(?P<proto>[a-z]+)/(?P<host>\[[0-9a-fA-F:]+\]|[^:/\[\]]+):(?P<port>[0-9]+)$")
# A block given (outputs.ros2, .mcap, .foxglove) is on unless it says enabled: false; absent, it is off.
ON_WHEN_GIVEN = "; a block given is on unless this is false"


@dataclass(frozen=True)
class StaticTrajectory:
    """A camera that does not move. Pose: camera optical frame to world."""

    translation: tuple[float, float, float] = vector("the camera's position", 3, (0.0, 0.0, 0.0), unit="m",
                                                     bound=MAX_EXTENT_M)  # fmt: skip
    rotation_rpy_deg: tuple[float, float, float] = vector("roll, pitch, yaw; R = Rz Ry Rx", 3, (0.0, 0.0, 0.0),
                                                          unit="deg", bound=MAX_ANGLE_DEG)  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class OrbitTrajectory:
    """A camera on a horizontal circle around ``centre_m``, always looking at it (world "up" is -y, docs/formats.md).

    At angle 0 the camera sits at centre + (0, -height, -radius), looking along +z; the angle grows towards +x.
    With ``arc_deg`` < 360 the camera swings back and forth over +-arc/2 (sinusoidally) instead of circling.
    """

    centre_m: tuple[float, float, float] = vector("the point looked at", 3, unit="m", bound=MAX_EXTENT_M)
    radius_m: float = number("horizontal distance to the centre", unit="m", lo=0.0, lo_open=True, hi=MAX_EXTENT_M)
    height_m: float = number("camera height above the centre (world up is -y)", 0.0, unit="m", lo=-MAX_EXTENT_M,
                             hi=MAX_EXTENT_M)  # fmt: skip
    period_s: float = number("one revolution, or one full swing", unit="s", lo=1.0 / MAX_FPS, hi=MAX_PERIOD_S)
    arc_deg: float = number("360: full circles; less: a swing over +-arc/2", 360.0, unit="deg", lo=0.0,
                            lo_open=True, hi=360.0)  # fmt: skip
    start_deg: float = number("angle at t = 0; at 0 the camera is at centre + (0, -height, -radius)", 0.0,
                              unit="deg", lo=-MAX_ANGLE_DEG, hi=MAX_ANGLE_DEG)  # fmt: skip


@dataclass(frozen=True)
class PosesFileTrajectory:
    """Poses and stamps read from a capture folder's ``frames.csv`` (docs/formats.md), played at their own stamps."""

    path: str = string("a capture folder or its frames.csv (relative to this file; absolute once loaded)")
    speed: float = number("playback speed: 2.0 plays twice as fast", 1.0, lo=MIN_SPEED, hi=MAX_SPEED)
    loop: bool = boolean("start again after the last pose (stamps keep increasing)", True)


Trajectory = StaticTrajectory | OrbitTrajectory | PosesFileTrajectory
TRAJECTORIES = {"static": StaticTrajectory, "orbit": OrbitTrajectory, "poses_file": PosesFileTrajectory}
TRAJECTORY_KINDS = tuple(TRAJECTORIES)


@dataclass(frozen=True)
class ZenohOutput:
    """Live publishing over Zenoh: the node listens on ``endpoint``; clients connect to it."""

    enabled: bool = boolean("publish over Zenoh (on unless false)", True)
    endpoint: str = string(f"where the node listens: PROTO/HOST:PORT, PROTO one of {', '.join(ZENOH_PROTOCOLS)}; "
                           "loopback unless allow_remote", f"tcp/{LOOPBACK_HOST}:{DEFAULT_ZENOH_PORT}")  # fmt: skip
    allow_remote: bool = boolean("allow a non-loopback endpoint", False)


@dataclass(frozen=True)
class Ros2Output:
    """Live publishing over ROS 2 DDS (Cyclone DDS): rt/<topic>, ROS 2 type names and QoS; off unless asked."""

    enabled: bool = boolean("publish over ROS 2 DDS (Cyclone DDS)" + ON_WHEN_GIVEN, False)
    domain_id: int = integer("the ROS_DOMAIN_ID", 0, lo=0, hi=MAX_DOMAIN_ID)
    peers: tuple[str, ...] = strings(f"1 to {MAX_PEERS} hosts discovery is sent to (unicast; multicast stays off); "
                                     "loopback unless allow_remote", (LOOPBACK_HOST,))  # fmt: skip
    allow_remote: bool = boolean("allow non-loopback peers, and the network interface instead of loopback", False)


@dataclass(frozen=True)
class McapOutput:
    """Recording to one MCAP file with the ``ros2`` profile (ros2msg schemas, CDR messages)."""

    enabled: bool = boolean("record to one MCAP file (ros2 profile)" + ON_WHEN_GIVEN, False)
    path: str | None = string("the .mcap file, relative to this file (its folder is created); required when "
                              "enabled", None)  # fmt: skip
    overwrite: bool = boolean("replace an existing file instead of refusing to start", False)
    chunk_size_bytes: int = integer("a chunk is written once it holds this much (before compression)", 1024 * 1024,
                                    unit="B", lo=1, hi=MAX_CHUNK_BYTES)  # fmt: skip
    flush_period_s: float = number("... or once it is this old: bounds what a SIGKILL loses", 1.0, unit="s", lo=0.0,
                                   lo_open=True, hi=3600.0)  # fmt: skip
    compression: str = string("chunk compression", "zstd", choices=MCAP_COMPRESSIONS)
    max_bytes: int | None = integer("finish the file (and stop recording) before it would grow past this", None,
                                    unit="B", lo=MIN_MCAP_BYTES, hi=MAX_COUNT)  # fmt: skip
    max_duration_s: float | None = number("... or once it spans this many seconds of stamps", None, unit="s", lo=0.0,
                                          lo_open=True, hi=MAX_PERIOD_S)  # fmt: skip


@dataclass(frozen=True)
class FoxgloveOutput:
    """Live viewing through the Foxglove WebSocket server (off unless asked)."""

    enabled: bool = boolean("serve the Foxglove WebSocket" + ON_WHEN_GIVEN, False)
    host: str = string("bind address, loopback unless allow_remote", LOOPBACK_HOST)
    port: int = integer("the WebSocket port", DEFAULT_FOXGLOVE_PORT, lo=1, hi=65535)
    allow_remote: bool = boolean("allow a non-loopback host", False)
    backlog_messages: int = integer("per-client outgoing buffer; the oldest message is dropped for a slow viewer", 8,
                                    lo=1, hi=100_000)  # fmt: skip


@dataclass(frozen=True)
class Outputs:
    """What is published, and where."""

    zenoh: ZenohOutput = section("live over Zenoh", ZenohOutput)
    ros2: Ros2Output = section("live over ROS 2 DDS, as a stock ROS 2 sees it", Ros2Output)
    mcap: McapOutput = section("a recording", McapOutput)
    foxglove: FoxgloveOutput = section("live viewing", FoxgloveOutput)
    ir: bool = boolean("publish ir/image_raw (and ir/camera_info)", True)
    pointcloud: bool = boolean("publish depth/points", False)
    color: bool = boolean("publish the colour camera (the sensor's color: section, rendered when this is true) and "
                          "the depth registered to it: rgb/image_raw and depth_registered/image_raw (openni), "
                          "camera/color/image_raw and camera/aligned_depth_to_color/image_raw (realsense), each with "
                          "its camera_info", False)  # fmt: skip
    tf: bool = boolean("publish /tf (scene -> camera_link) every frame; false when the robot's own tree (its URDF) "
                       "gives camera_link its parent", True)  # fmt: skip
    camera_qos: str = string("QoS of the camera's topics (images, camera_info, points) on the ROS 2 DDS output and in "
                             "the MCAP's offers: reliable (keep last 5, realsense2_camera's: reliable and best-effort "
                             "subscribers both get frames, a stalled one does not hold the node) or sensor_data (best "
                             "effort)", "reliable", choices=("reliable", "sensor_data"))  # fmt: skip
    world_z_up: bool = boolean("/tf_static world (z up, REP 103) -> scene (y down); false: world is the scene's "
                               "frame", True)  # fmt: skip


@dataclass(frozen=True, kw_only=True)
class LaunchConfig:
    """A launch file, validated, with its files loaded: ``sensor``, ``scene`` and ``model`` hold what the file's
    paths name (a SensorConfig, a SceneConfig, a Model), the other fields the file's values."""

    sensor: SensorConfig = string("a sensor file (docs/formats.md); may be left out with model: (then it is the "
                                  "model's)")  # fmt: skip
    model: Model | None = string("a dds train checkpoint or dds export ONNX file; given with sensor:, they must "
                                 "agree; null: the sensor's nominal model", None)  # fmt: skip
    scene: SceneConfig = string("a scene file (docs/formats.md)")
    fps: float | None = number("frames per second; not given with a poses_file trajectory (its stamps set the pace)",
                               unit="Hz", lo=MIN_FPS, hi=MAX_FPS)  # fmt: skip
    backend: str = string("the simulator's backend (onnxruntime: dds_export.ort_backend.OrtSimulator)", "torch",
                          choices=BACKENDS)  # fmt: skip
    seed: int = integer("noise seed: same seed and poses, same frames", 0, lo=0, hi=MAX_SEED)
    namespace: str = string("topics live under it: an absolute ROS name (/camera, /robot/front)", "/camera")
    topic_profile: str = string("the camera's topic names: openni (depth/image_rect_raw, ir/image_raw mono16, the "
                                "Kinect's own ROS driver's layout) or realsense (realsense2_camera's: "
                                "camera/depth/image_rect_raw, camera/infra1/image_rect_raw mono8 in "
                                "camera_infra1_optical_frame, camera/depth/color/points); clients pass the same to "
                                "rs.pipeline(topics=...)", "openni", choices=("openni", "realsense"))  # fmt: skip
    max_frames: int | None = integer("stop after this many frames; null: until SIGINT or SIGTERM", None, lo=1,
                                     hi=MAX_COUNT)  # fmt: skip
    overlap_capture: bool = boolean("capture the next frame on a worker thread while this one is matched and "
                                    "published (dds_node/overlap.py; the same frames either way)", True)  # fmt: skip
    torch_threads: int | None = integer("torch intra-op threads of the node's thread (the matcher); null: torch's "
                                        "default (the cores). 1 can be faster on a machine other processes load "
                                        "(docs/node.md#frame-rate)", None, lo=1, hi=1024)  # fmt: skip
    status_period_s: float = number("how often the achieved rate is measured, logged and published", 1.0, unit="s",
                                    lo=0.0, lo_open=True, hi=3600.0)  # fmt: skip
    trajectory: Trajectory = section("the camera's path, pose = camera optical frame to world", REQUIRED)
    outputs: Outputs = section("what is published, and where", Outputs)
    source: str = ""  # the launch file (for messages); not a file key


def is_loopback(host: str) -> bool:
    """True for localhost, 127.0.0.0/8 and ::1."""
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_endpoint(f: Fields, key: str, ep: str, allow_remote: bool) -> str:
    m = _ENDPOINT_RE.match(ep)
    if m is None or m["proto"] not in ZENOH_PROTOCOLS or not 1 <= int(m["port"]) <= 65535:
        raise f.error(key, f"expected PROTO/HOST:PORT with PROTO one of {', '.join(ZENOH_PROTOCOLS)} and a port in "
                           f"1..65535, got {brief(ep)}")  # fmt: skip
    require_loopback(f, key, m["host"], allow_remote, "publish beyond this host")
    return ep


def require_loopback(f: Fields, key: str, host: str, allow_remote: bool, beyond: str) -> None:
    """The network rule: ``host`` must be a loopback address unless the launch file sets ``allow_remote``."""
    if not allow_remote and not is_loopback(host):
        raise f.error(key, f"{host} is not a loopback address; set allow_remote: true to {beyond}")


def _parse_zenoh(f: Fields) -> ZenohOutput:
    v = read_settings(ZenohOutput, f)
    _check_endpoint(f, "endpoint", v["endpoint"], v["allow_remote"])
    return ZenohOutput(**v)


def _parse_ros2(f: Fields) -> Ros2Output:
    allow = read_field(f, Ros2Output, "allow_remote")
    peers = f.raw("peers", list(setting_of(Ros2Output, "peers")[2]))
    if not isinstance(peers, list) or not 1 <= len(peers) <= MAX_PEERS:
        raise f.error("peers", f"expected a list of 1 to {MAX_PEERS} hosts, got {brief(peers)}")
    for i, host in enumerate(peers):
        if not isinstance(host, str) or not _HOST_RE.match(host):
            raise f.error(f"peers[{i}]", f"expected an IP address or a host name, got {brief(host)}")
        require_loopback(f, f"peers[{i}]", host, allow, "discover beyond this host")
    out = Ros2Output(
        enabled=read_field(f, Ros2Output, "enabled", True),
        domain_id=read_field(f, Ros2Output, "domain_id"),
        peers=tuple(peers),
        allow_remote=allow,
    )
    f.done()
    return out


def _parse_mcap(f: Fields, base_dir: Path) -> McapOutput:
    enabled = read_field(f, McapOutput, "enabled", True)
    path = f.path_value("path", base_dir) if enabled else f.path_value("path", base_dir, None)
    overwrite = read_field(f, McapOutput, "overwrite")
    if enabled and path.exists() and not overwrite:
        raise f.error("path", f"{path} already exists (set overwrite: true to replace it)")
    rest = ("chunk_size_bytes", "flush_period_s", "compression", "max_bytes", "max_duration_s")
    out = McapOutput(enabled=enabled, path=None if path is None else str(path), overwrite=overwrite,
                     **{name: read_field(f, McapOutput, name) for name in rest})  # fmt: skip
    f.done()
    return out


def _parse_foxglove(f: Fields) -> FoxgloveOutput:
    allow = read_field(f, FoxgloveOutput, "allow_remote")
    host = read_field(f, FoxgloveOutput, "host")
    require_loopback(f, "host", host, allow, "serve beyond this host")
    out = FoxgloveOutput(
        enabled=read_field(f, FoxgloveOutput, "enabled", True),
        host=host,
        port=read_field(f, FoxgloveOutput, "port"),
        allow_remote=allow,
        backlog_messages=read_field(f, FoxgloveOutput, "backlog_messages"),
    )
    f.done()
    return out


def _parse_trajectory(f: Fields, base_dir: Path) -> Trajectory:
    kind = f.string("kind", choices=TRAJECTORY_KINDS)
    v = read_settings(TRAJECTORIES[kind], f)
    if kind == "poses_file":
        path = f.resolve("path", v["path"], base_dir)
        if path.is_dir():
            path = path / "frames.csv"
        if not path.is_file():
            raise f.error("path", f"file not found: {path}")
        v["path"] = str(path)
    return TRAJECTORIES[kind](**v)


def _parse_outputs(f: Fields | None, base_dir: Path) -> Outputs:
    if f is None:
        return Outputs()
    parsers = {"zenoh": _parse_zenoh, "ros2": _parse_ros2, "mcap": lambda mf: _parse_mcap(mf, base_dir),
               "foxglove": _parse_foxglove}  # fmt: skip
    return Outputs(**read_settings(Outputs, f, parsers))


def _parse_namespace(f: Fields) -> str:
    ns = read_field(f, LaunchConfig, "namespace")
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
    model_path = f.path_value("model", base_dir, None, must_exist="file")
    sensor_path = None
    if model_path is None or f.has("sensor"):
        sensor_path = f.path_value("sensor", base_dir, must_exist="file")
    scene_path = f.path_value("scene", base_dir, must_exist="file")
    trajectory = _parse_trajectory(f.sub("trajectory", required=True), base_dir)
    if isinstance(trajectory, PosesFileTrajectory):
        if f.has("fps") and f.data["fps"] is not None:
            raise f.error("fps", "not used with a poses_file trajectory (its stamps set the pace); remove it")
        f.used.add("fps")
        fps = None
    else:
        fps = read_field(f, LaunchConfig, "fps")
    values = {name: read_field(f, LaunchConfig, name) for name in ("backend", "seed")}
    values["namespace"] = _parse_namespace(f)
    keys = ("max_frames", "status_period_s", "overlap_capture", "torch_threads", "topic_profile")
    values.update({name: read_field(f, LaunchConfig, name) for name in keys})
    outputs = _parse_outputs(f.sub("outputs"), base_dir)
    f.done()
    if not (outputs.zenoh.enabled or outputs.ros2.enabled or outputs.mcap.enabled or outputs.foxglove.enabled):
        raise ConfigError(source, "outputs", "every output is disabled; enable zenoh, ros2, mcap or foxglove")
    model = None if model_path is None else load_model(model_path)
    if model is None:
        sensor = load_sensor(sensor_path)
    else:
        sensor = model.sensor if sensor_path is None else check_sensor_agrees(model, sensor_path)
    if outputs.color:  # the renderer draws the colour camera only when the sensor says so
        sensor = sensor.with_color()
    scene = load_scene(scene_path)
    if outputs.mcap.enabled:  # the recording never replaces a file the node reads
        poses = trajectory.path if isinstance(trajectory, PosesFileTrajectory) else None
        inputs = read_files(source, model_path, sensor_path, sensor, scene, poses)
        check_outputs([outputs.mcap.path], inputs, overwrite=outputs.mcap.overwrite, field="outputs.mcap.path")
    return LaunchConfig(sensor=sensor, model=model, scene=scene, fps=fps, trajectory=trajectory, outputs=outputs,
                        source=str(source), **values)  # fmt: skip


def load_launch(path: str | Path) -> LaunchConfig:
    """Load and validate a launch file. Raises ConfigError naming the file and the field."""
    path = Path(path)
    return parse_launch(read_yaml(path), path, path.parent)


def launch_key_rows() -> list[tuple[str, str, str, str]]:
    """(file key, default, unit, meaning) of every launch file key, in file order; a trajectory's keys are
    ``trajectory.KEY``, their meaning led by the kind that reads them."""
    rows = key_rows(LaunchConfig)
    kind = ("trajectory.kind", "(required)", "", f"{setting_of(LaunchConfig, 'trajectory')[1].doc} (one of "
            f"{', '.join(TRAJECTORY_KINDS)})")  # fmt: skip
    trajectory = [kind] + [(key, default, unit, f"{name}: {doc}") for name, cls in TRAJECTORIES.items()
                           for key, default, unit, doc in key_rows(cls, "trajectory.")]  # fmt: skip
    at = next(i for i, row in enumerate(rows) if row[0].startswith("outputs."))  # trajectory comes before outputs
    return rows[:at] + trajectory + rows[at:]


def launch_key_table() -> list[str]:
    """The launch file's keys as markdown table rows, ``| key | default | unit | meaning |`` (header first)."""
    return ["| key | default | unit | meaning |", "|---|---|---|---|"] + [
        "| `{}` | {} | {} | {} |".format(*row) for row in launch_key_rows()
    ]
