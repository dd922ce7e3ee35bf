"""Adversarial input and kills (issue 14): nothing lost, nothing written outside ``--out``, no blow-up, no traceback."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys
import time

import pytest
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer

from dds_node.recover import recover_mcap, temporary_path
from tests.conftest import KINECT, ROOT

MESH = ROOT / "configs" / "scenes" / "meshes" / "torus.ply"


def run_module(module: str, *args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, cwd=ROOT, **kwargs)


def one_error_line(r: subprocess.CompletedProcess) -> str:
    """The whole of stderr, checked to be one line with no traceback, from a run that exited 2."""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    return lines[0]


# ---------------------------------------------------------------------------------------------------- recover (1)


def write_mcap(path, messages: int = 3, *, finish: bool = False) -> bytes:
    """A small recording; unfinished (no summary, no footer) unless ``finish``."""
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="ros2", library="test")
        schema = w.register_schema("std_msgs/msg/String", "ros2msg", b"string data")
        channel = w.register_channel("/chatter", "cdr", schema)
        for i in range(messages):
            w.add_message(channel, log_time=i, data=b"message %d" % i, publish_time=i)
        if finish:
            w.finish()
        else:
            w.flush()  # what a SIGKILL leaves: the chunks on disk, no summary, no footer
    return path.read_bytes()


def message_count(path) -> int:
    with open(path, "rb") as fh:
        return make_reader(fh).get_summary().statistics.message_count


@pytest.mark.parametrize("link", ["same", "relative", "symlink", "hardlink"])
def test_recover_refuses_to_write_onto_its_source(tmp_path, link):
    src = tmp_path / "k.mcap"
    before = write_mcap(src)
    dst = {"same": src, "relative": tmp_path / "." / "k.mcap", "symlink": tmp_path / "l.mcap",
           "hardlink": tmp_path / "h.mcap"}[link]  # fmt: skip
    if link == "symlink":
        dst.symlink_to(src)
    elif link == "hardlink":
        os.link(src, dst)
    line = one_error_line(run_module("dds_node.recover", str(src), str(dst)))
    assert "source" in line and str(dst) in line
    assert src.read_bytes() == before
    assert not temporary_path(dst).exists()


def test_recover_writes_atomically_and_follows_the_umask(tmp_path):
    src, dst = tmp_path / "k.mcap", tmp_path / "out.mcap"
    write_mcap(src, 5)
    old = os.umask(0o022)
    try:
        r = recover_mcap(src, dst)
    finally:
        os.umask(old)
    assert r.messages == 5 and message_count(dst) == 5
    assert stat.S_IMODE(dst.stat().st_mode) == 0o644
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.mcap", "out.mcap"]


def test_a_garbage_source_leaves_the_destination_as_it_was(tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(os.urandom(4096))
    one_error_line(run_module("dds_node.recover", str(garbage), str(tmp_path / "new.mcap")))
    existing = tmp_path / "old.mcap"
    existing.write_bytes(b"an earlier recovery")
    one_error_line(run_module("dds_node.recover", str(garbage), str(existing)))
    assert existing.read_bytes() == b"an earlier recovery"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["garbage.mcap", "old.mcap"]


def _stalled_recover(tmp_path, dst):
    """A recover reading a FIFO that has sent the first records and then stalls; returns it once its temporary
    file exists (it is then mid-recovery)."""
    fifo = tmp_path / "live.mcap"
    os.mkfifo(fifo)
    proc = subprocess.Popen([sys.executable, "-m", "dds_node.recover", str(fifo), str(dst)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    feed = open(fifo, "wb")  # noqa: SIM115 - held open (and stalled) until the test closes it
    feed.write(write_mcap(tmp_path / "first.mcap", 2)[:200])
    feed.flush()
    deadline = time.monotonic() + 20
    while not temporary_path(dst).exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    if not temporary_path(dst).exists():
        proc.kill()
        feed.close()
        pytest.fail(f"no temporary file {temporary_path(dst)} while recovering: {proc.communicate()}")
    return proc, feed


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signalled_recover_leaves_nothing_behind(tmp_path, signum):
    dst = tmp_path / "out.mcap"
    dst.write_bytes(b"kept")
    proc, feed = _stalled_recover(tmp_path, dst)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=30)
    feed.close()
    assert proc.returncode == 128 + signum and "interrupted" in err and "Traceback" not in err, err
    assert dst.read_bytes() == b"kept" and not temporary_path(dst).exists()


def test_the_next_recover_removes_a_killed_runs_temporary(tmp_path):
    dst = tmp_path / "out.mcap"
    proc, feed = _stalled_recover(tmp_path, dst)
    proc.kill()
    proc.communicate(timeout=30)
    feed.close()
    assert temporary_path(dst).exists() and not dst.exists()  # what SIGKILL leaves
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\0" * 100)
    one_error_line(run_module("dds_node.recover", str(garbage), str(dst)))
    assert not temporary_path(dst).exists() and not dst.exists()
    temporary_path(dst).write_bytes(b"stale")
    os.chmod(temporary_path(dst), 0o600)
    src = tmp_path / "k.mcap"
    write_mcap(src, 4)
    assert run_module("dds_node.recover", str(src), str(dst)).returncode == 0
    assert message_count(dst) == 4 and not temporary_path(dst).exists()
    assert stat.S_IMODE(dst.stat().st_mode) == 0o666 & ~_current_umask()


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# ------------------------------------------------------------------------------------------- object names (2)


@pytest.fixture(scope="module")
def small_sensor(tmp_path_factory):
    """The Kinect preset at 160 x 120 (today's code renders these scenes, so failing on it stays quick)."""
    data = yaml.safe_load(KINECT.read_text())
    data["image"] = {"width_px": 160, "height_px": 120}
    data["intrinsics"] = {"fx_px": 143.1, "fy_px": 143.1, "cx_px": 79.5, "cy_px": 59.5}
    data["pattern"]["focal_px"] = 115.0
    path = tmp_path_factory.mktemp("sensor") / "small.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def tree(root) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


@pytest.mark.parametrize("names", [["../../x"], ["ABSOLUTE"], ["a/b"], ["part", "part"]])
def test_object_names_cannot_write_outside_out(tmp_path, small_sensor, capsys, names):
    from dds_model.cli import main

    work = tmp_path / "deep" / "work"
    work.mkdir(parents=True)
    names = [str(tmp_path / "abs") if n == "ABSOLUTE" else n for n in names]
    objects = [{"name": n, "mesh": str(MESH), "scale": 0.001, "pose": {"translation": [0.0, 0.1 * i, 1.1]}}
               for i, n in enumerate(names)]  # fmt: skip
    scene = work / "scene.yaml"
    scene.write_text(yaml.safe_dump({"objects": objects}))
    before = tree(tmp_path)
    code = main(["simulate", "--sensor", str(small_sensor), "--scene", str(scene), "--out", str(work / "out")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert f"{scene}: objects[{len(names) - 1}].name:" in err
    assert tree(tmp_path) == before  # no mesh copy outside --out, no --out, no temporary folder


def test_a_scene_built_in_code_is_checked_before_anything_is_written(tmp_path):
    from dds_model.config import load_scene, load_sensor
    from dds_model.errors import ConfigError
    from dds_model.io import CaptureWriter

    scene = load_scene(ROOT / "configs" / "scenes" / "mesh_part.yaml")
    ring = scene.objects[1]
    bad = scene.__class__(objects=(ring.__class__(**{**ring.__dict__, "name": "../x"}),), source="code")
    with pytest.raises(ConfigError, match=r"objects\[0\]\.name"):
        CaptureWriter(tmp_path / "out", load_sensor(KINECT), bad)
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------- bounded YAML parsing (3)

LAUGHS = "\n".join(
    ['a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    + [f"{b}: &{b} [{','.join([f'*{a}'] * 9)}]" for a, b in zip("abcdefgh", "bcdefghi", strict=True)]
)  # 9^9 "lol"s in a few hundred bytes
BOMBS = {
    "sensor": LAUGHS + "\nname: *i\n",
    "scene": LAUGHS + "\nobjects: [{name: *i, primitive: plane, size: [1, 1]}]\n",
    "launch": LAUGHS + "\nsensor: *i\n",
}
# Loads each file in a fresh interpreter, its address space capped 1 GiB above what the imports took (today's code
# takes gigabytes printing the value), and reports the time, the growth of its peak RSS and the error's message.
MEASURE = """
import json, resource, sys, time
from dds_model.config import load_scene, load_sensor
from dds_model.errors import ConfigError
from dds_node.launch import load_launch
vm_kib = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmSize:"))
resource.setrlimit(resource.RLIMIT_AS, ((vm_kib + (1 << 20)) << 10,) * 2)
out = {}
for kind, path in zip(("sensor", "scene", "launch"), sys.argv[1:]):
    rss0, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, time.monotonic()
    try:
        {"sensor": load_sensor, "scene": load_scene, "launch": load_launch}[kind](path)
        message = None
    except ConfigError as exc:
        message = str(exc)
    grew_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    out[kind] = {"seconds": time.monotonic() - t0, "grew_mb": grew_mb, "message": message}
print(json.dumps(out))
"""


def test_a_yaml_alias_bomb_fails_fast_in_little_memory(tmp_path):
    import json

    paths = []
    for kind, text in BOMBS.items():
        paths.append(tmp_path / f"{kind}.yaml")
        paths[-1].write_text(text)
    r = subprocess.run([sys.executable, "-c", MEASURE, *map(str, paths)], capture_output=True, text=True, cwd=ROOT,
                       timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    for kind, got in json.loads(r.stdout).items():
        assert got["seconds"] < 2 and got["grew_mb"] < 300, (kind, got)
        assert got["message"] is not None and "\n" not in got["message"] and len(got["message"]) < 300, (kind, got)
        assert got["message"].startswith(str(tmp_path / kind)), got


def test_error_messages_quote_a_few_dozen_characters_of_a_value(tmp_path):
    from dds_model.config import load_sensor
    from dds_model.errors import ConfigError

    data = yaml.safe_load(KINECT.read_text())
    data["n_sub"] = "x" * 100_000
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"n_sub: expected an integer, got 'x+\.\.\.x+'$") as info:
        load_sensor(path)
    assert len(info.value.message) < 100


def _write(path, text: str | bytes):
    (path.write_bytes if isinstance(text, bytes) else path.write_text)(text)
    return path


WALL_SCENE = ROOT / "configs" / "scenes" / "wall.yaml"


@pytest.mark.parametrize(
    ("which", "content", "needle"),
    [
        ("sensor", KINECT.read_text().encode("utf-16"), "not UTF-8"),
        ("scene", WALL_SCENE.read_text().replace("wall", "caf\xe9").encode("latin-1"), "not UTF-8"),
        ("launch", f"sensor: {KINECT}\nscene: {WALL_SCENE}\n".encode("utf-16-le"), "UTF-16"),
        ("sensor", "name: " + "[" * 100_000 + "]" * 100_000 + "\n", "nested more than"),
        ("sensor", "unknown_key: 1\n" + "#" * (1 << 20) + "\n", "larger than"),
        ("sensor", "name: 2001-02-30\n", "not valid YAML"),
        ("launch", "sensor: &a [*a]\n", "inside its own anchor"),
    ],
)
def test_unreadable_yaml_is_one_line_and_exit_2(tmp_path, capsys, which, content, needle):
    from dds_model.cli import main

    bad = _write(tmp_path / f"bad_{which}.yaml", content)
    if which == "launch":
        argv = ["node", "--launch", str(bad)]
    else:
        files = {"sensor": str(KINECT), "scene": str(WALL_SCENE), which: str(bad)}
        argv = ["simulate", "--sensor", files["sensor"], "--scene", files["scene"], "--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and str(bad) in err and needle in err, err[:2000]
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------ the node's outputs (4 = 9)

FACELESS_PLY = (
    "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
    "element face 0\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n"
)


def test_a_renderer_that_fails_to_build_leaves_no_recording(tmp_path, capsys):
    from dds_model.cli import main

    (tmp_path / "flat.ply").write_text(FACELESS_PLY)  # a file load_scene accepts; the renderer cannot build it
    (tmp_path / "scene.yaml").write_text("objects:\n  - {name: flat, mesh: flat.ply}\n")
    launch = tmp_path / "launch.yaml"
    launch.write_text(yaml.safe_dump({
        "sensor": str(KINECT), "scene": "scene.yaml", "fps": 5, "trajectory": {"kind": "static"},
        "outputs": {"zenoh": {"enabled": False}, "mcap": {"path": "rec.mcap"}},
    }))  # fmt: skip
    for _ in range(2):  # the second start meets the same error, not "rec.mcap already exists"
        assert main(["node", "--launch", str(launch)]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and "objects[0].mesh: mesh has no faces" in err, err
        assert not (tmp_path / "rec.mcap").exists()
