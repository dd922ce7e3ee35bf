"""Adversarial input and kills (issue 14): nothing lost, nothing written outside ``--out``, no blow-up, no traceback."""

from __future__ import annotations

import os
import re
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
    line = one_error_line(run_module("dds_model.cli", "recover", str(src), str(dst)))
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
    one_error_line(run_module("dds_model.cli", "recover", str(garbage), str(tmp_path / "new.mcap")))
    existing = tmp_path / "old.mcap"
    existing.write_bytes(b"an earlier recovery")
    one_error_line(run_module("dds_model.cli", "recover", str(garbage), str(existing)))
    assert existing.read_bytes() == b"an earlier recovery"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["garbage.mcap", "old.mcap"]


def _stalled_recover(tmp_path, dst):
    """A recover reading a FIFO that has sent the first records and then stalls; returns it once its temporary
    file exists (it is then mid-recovery)."""
    fifo = tmp_path / "live.mcap"
    os.mkfifo(fifo)
    proc = subprocess.Popen([sys.executable, "-m", "dds_model.cli", "recover", str(fifo), str(dst)], cwd=ROOT,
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
    one_error_line(run_module("dds_model.cli", "recover", str(garbage), str(dst)))
    assert not temporary_path(dst).exists() and not dst.exists()
    temporary_path(dst).write_bytes(b"stale")
    os.chmod(temporary_path(dst), 0o600)
    src = tmp_path / "k.mcap"
    write_mcap(src, 4)
    assert run_module("dds_model.cli", "recover", str(src), str(dst)).returncode == 0
    assert message_count(dst) == 4 and not temporary_path(dst).exists()
    assert stat.S_IMODE(dst.stat().st_mode) == 0o666 & ~_current_umask()


def _current_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# ------------------------------------------------------------------------------------------- object names (2)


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
    from dds_model.base.errors import ConfigError
    from dds_model.config import load_scene, load_sensor
    from dds_model.data.io import CaptureWriter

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
from dds_model.base.errors import ConfigError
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
    from dds_model.base.errors import ConfigError
    from dds_model.config import load_sensor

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


# ------------------------------------------------------------------ shared inputs of the checks below (5 to 11)


@pytest.fixture(scope="module")
def capture(tmp_path_factory, small_sensor):
    """A one-frame 160 x 120 capture of a wall (simulated once for the module)."""
    from dds_model.config import load_scene, load_sensor
    from dds_model.data.simulator import simulate_capture

    out = tmp_path_factory.mktemp("capture") / "cap"
    return simulate_capture(load_sensor(small_sensor), load_scene(WALL_SCENE), out, frames=1)


def copy_capture(capture, dst, edit_depth=None, frames_csv=None):
    import shutil

    import cv2
    import numpy as np

    shutil.copytree(capture, dst)
    if edit_depth is not None:
        depth = cv2.imread(str(dst / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(dst / "depth" / "000000.png"), edit_depth(depth).astype(np.uint16))
    if frames_csv is not None:
        (dst / "frames.csv").write_bytes(frames_csv if isinstance(frames_csv, bytes) else frames_csv.encode())
    return dst


def cli(capsys, *argv) -> str:
    """``dds ARGV`` in this process: the one line it printed, checked to be a one-line error with exit 2."""
    from dds_model.cli import main

    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (code, err[-2000:])
    return err.strip()


def sensor_with(tmp_path, small_sensor, name="s.yaml", **edits):
    """The small sensor with dotted fields replaced (``pattern__tiles=[...]`` sets pattern.tiles)."""
    data = yaml.safe_load(small_sensor.read_text())
    for key, value in edits.items():
        *parents, leaf = key.split("__")
        node = data
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


# ------------------------------------------------------------------- inputs never overwritten (5)


def test_train_never_writes_onto_its_inputs(tmp_path, capsys, capture, small_sensor):
    cap = copy_capture(capture, tmp_path / "cap")
    sensor = tmp_path / "fit.sensor.yaml"
    sensor.write_text(small_sensor.read_text())
    before = {p: p.read_bytes() for p in [*cap.rglob("*.*"), sensor]}
    for out in (cap / "scene.yaml", cap / "frames.csv", sensor, tmp_path / "fit.pt"):  # fit.pt -> fit.sensor.yaml
        line = cli(capsys, "train", cap, "--sensor", sensor, "--params", "xi", "--out", out, "--overwrite")
        assert "is the input" in line, line
    assert {p: p.read_bytes() for p in before} == before
    assert not (tmp_path / "fit.pt").exists()


def test_existing_outputs_need_overwrite(tmp_path, capsys, capture, small_sensor):
    ckpt, onnx = tmp_path / "old.pt", tmp_path / "old.onnx"
    ckpt.write_bytes(b"an earlier run")
    onnx.write_bytes(b"an earlier export")
    line = cli(capsys, "train", capture, "--sensor", small_sensor, "--params", "xi", "--out", ckpt)
    assert "--overwrite" in line
    assert "--overwrite" in cli(capsys, "export", "--sensor", small_sensor, "--out", onnx)
    assert "is the input" in cli(capsys, "export", "--sensor", small_sensor, "--out", small_sensor)
    assert ckpt.read_bytes() == b"an earlier run" and onnx.read_bytes() == b"an earlier export"
    bench_out = tmp_path / "bench.json"
    bench_out.write_text("{}")
    assert "--overwrite" in cli(capsys, "bench", "--quick", "--sensor", small_sensor, "--out", bench_out)
    assert bench_out.read_text() == "{}"


def test_simulate_replaces_a_capture_only_with_overwrite(tmp_path, capsys, capture, small_sensor):
    from dds_model.cli import main

    out = copy_capture(capture, tmp_path / "out")
    stamp = (out / "frames.csv").stat().st_mtime_ns
    argv = ["simulate", "--sensor", small_sensor, "--scene", WALL_SCENE, "--out", out]
    assert "--overwrite" in cli(capsys, *argv)
    assert (out / "frames.csv").stat().st_mtime_ns == stamp
    assert main([str(a) for a in argv] + ["--overwrite", "--frames", "2"]) == 0
    assert len((out / "frames.csv").read_text().splitlines()) == 3
    (out / "notes.txt").write_text("mine")  # a folder holding anything else is never replaced
    assert "notes.txt" in cli(capsys, *argv, "--overwrite")
    assert (out / "notes.txt").read_text() == "mine"
    assert "holds the input" in cli(capsys, "simulate", "--sensor", out / "sensor.yaml", "--scene", WALL_SCENE,
                                    "--out", out, "--overwrite")  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# ------------------------------------------------------------------------ one line, exit 2 (6)


def test_every_listed_traceback_is_one_line(tmp_path, capsys, capture, small_sensor):
    out = tmp_path / "out"
    sim = ["simulate", "--scene", WALL_SCENE, "--out", out, "--sensor"]
    assert "tiles" in cli(capsys, *sim, sensor_with(tmp_path, small_sensor, pattern__tiles=[0.5, 0.5]))
    assert "depth_range_m.min" in cli(capsys, *sim, sensor_with(tmp_path, small_sensor, depth_range_m__min=1e-30))
    assert "window_px" in cli(capsys, *sim, sensor_with(tmp_path, small_sensor, matching__window_px=1e308))
    assert "--seed" in cli(capsys, *sim, small_sensor, "--seed", 10**23)
    assert "--seed" in cli(capsys, *sim, small_sensor, "--seed", "1e23")
    (tmp_path / "file").write_text("")
    under_file = ["simulate", "--scene", WALL_SCENE, "--sensor", small_sensor, "--out", tmp_path / "file" / "x"]
    assert "which is a file" in cli(capsys, *under_file)
    t0 = time.monotonic()  # a folder no one may write (even root): refused before the work, not after
    assert "cannot be written" in cli(capsys, "simulate", "--scene", WALL_SCENE, "--sensor", small_sensor,
                                      "--out", "/sys/dds_robust_out")  # fmt: skip
    assert "cannot be written" in cli(capsys, "train", capture, "--sensor", small_sensor, "--params", "xi",
                                      "--out", "/sys/dds_robust.pt")  # fmt: skip
    assert "cannot be written" in cli(capsys, "diagnose", capture, "--out", "/sys/dds_robust_report")
    assert time.monotonic() - t0 < 20
    bad = tmp_path / "utf16.yaml"
    bad.write_bytes(small_sensor.read_text().encode("utf-16"))
    assert "not UTF-8" in cli(capsys, "bench", "--quick", "--sensor", bad, "--out", tmp_path / "b.json")
    assert "not UTF-8" in cli(capsys, "noise-study", "--sensor", small_sensor, "--fitted", bad, "--out", out)
    header = (capture / "frames.csv").read_text().splitlines()[0]
    latin = copy_capture(capture, tmp_path / "latin", frames_csv=(header + "\n0,0,d\xe9pth.png\n").encode("latin-1"))
    assert "frames.csv: not UTF-8" in cli(capsys, "train", latin, "--sensor", small_sensor, "--params", "xi",
                                          "--out", tmp_path / "c.pt")  # fmt: skip
    assert not out.exists() and not (tmp_path / "c.pt").exists()


def _launch(tmp_path, small_sensor, **fields):
    data = {"sensor": str(small_sensor), "scene": str(WALL_SCENE), "fps": 5, "trajectory": {"kind": "static"},
            "max_frames": 1, "outputs": {"zenoh": {"enabled": False}, "mcap": {"path": "rec.mcap"}}}  # fmt: skip
    data.update(fields)
    path = tmp_path / "launch.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_node_rates_out_of_bounds_are_one_line(tmp_path, capsys, capture, small_sensor):
    assert "fps: must be >=" in cli(capsys, "node", "--launch", _launch(tmp_path, small_sensor, fps=1e-12))
    poses = {"kind": "poses_file", "path": str(capture), "speed": 1e-300}
    launch = _launch(tmp_path, small_sensor, fps=None, trajectory=poses)
    assert "trajectory.speed: must be >=" in cli(capsys, "node", "--launch", launch)
    assert not (tmp_path / "rec.mcap").exists()


def test_bad_checkpoints_and_depth_are_one_line(tmp_path, capsys, capture, small_sensor):
    import torch

    from dds_model.config import load_sensor
    from dds_model.data.checkpoint import save_checkpoint
    from dds_model.sim.pipeline import DDSPipeline

    pipe = DDSPipeline(load_sensor(small_sensor))
    ckpt = save_checkpoint(tmp_path / "ok.pt", pipe, {"kind": "dds-train-1"})
    payload = torch.load(ckpt, weights_only=True)
    torch.save({**payload, "state_dict": list(payload["state_dict"].values())}, tmp_path / "list.pt")
    line = cli(capsys, "export", tmp_path / "list.pt", "--out", tmp_path / "x.onnx")
    assert "state_dict: expected a mapping" in line
    meta = {"kind": "dds-train-1", "config": {}, "train_state": {"step": "x"}}
    for bad_meta in (meta, "junk"):
        torch.save({**payload, "meta": bad_meta}, tmp_path / "meta.pt")
        line = cli(capsys, "train", capture, "--sensor", small_sensor, "--params", "xi", "--out", tmp_path / "meta.pt",
                   "--resume")  # fmt: skip
        assert "meta" in line, line
    far = copy_capture(capture, tmp_path / "far", edit_depth=lambda d: d * 0 + 65535)
    assert "no pixel of any frame has a depth" in cli(capsys, "diagnose", far, "--out", tmp_path / "r1")
    assert "--tile" in cli(capsys, "diagnose", capture, "--out", tmp_path / "r2", "--tile", 100000)
    assert "--tile" in cli(capsys, "diagnose", capture, "--out", tmp_path / "r2", "--tile", 100)  # > 160 / 2
    assert not any(p.name.startswith(("r1", "r2", "x.onnx")) for p in tmp_path.iterdir())


def test_a_corrupt_cached_kernel_library_is_rebuilt(tmp_path):
    # The build itself is replaced by a copy of a good library (a real build takes 15 s); what is tested is that a
    # damaged cached file is never loaded (dlopen of a cut-short .so can SIGBUS the process).
    script = """
import os, shutil, sys
from pathlib import Path
import dds_model.sim.matching_kernels as mf
good = mf._library_path(mf._compiler())
mf.load_kernel()  # builds (once per machine) or loads the real cache
os.environ["TORCH_EXTENSIONS_DIR"] = sys.argv[1]
lib = mf._library_path(mf._compiler())
lib.parent.mkdir(parents=True)
data = good.read_bytes()
shutil.copyfile(good, lib); mf.marker_path(lib).write_text(mf._digest(lib))
lib.write_bytes(data[: len(data) // 3])  # cut short after its marker was written
built = []
mf._build = lambda cxx, path: (built.append(path), shutil.copyfile(good, path),
                               mf.marker_path(path).write_text(mf._digest(path)))
mf.load_kernel.cache_clear()
mf.load_kernel()
print(len(built), lib.read_bytes() == data)
"""
    r = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True, cwd=ROOT,
                       timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["1", "True"]


# --------------------------------------------------------------------------- bounds before allocation (7)


@pytest.mark.parametrize(
    ("edits", "field"),
    [
        ({"image": {"width_px": 100000, "height_px": 75000}}, "image.width_px"),
        ({"image": {"width_px": 8192, "height_px": 8192}}, "image.width_px"),
        ({"pattern__tiles": [100000, 100000]}, "pattern.tiles"),
        ({"pattern__width_px": 100000}, "pattern.width_px"),
        ({"postprocess__hidden": 10**9}, "postprocess.hidden"),
    ],
)
def test_sizes_are_bounded_on_load(tmp_path, small_sensor, edits, field):
    from dds_model.base.errors import ConfigError
    from dds_model.config import load_sensor

    with pytest.raises(ConfigError, match=rf": {re.escape(field)}: .*(at most|<=)") as info:
        load_sensor(sensor_with(tmp_path, small_sensor, **edits))
    assert "\n" not in str(info.value)


def test_frames_and_fps_are_bounded(tmp_path, capsys, small_sensor):
    argv = ["simulate", "--sensor", small_sensor, "--scene", WALL_SCENE, "--out", tmp_path / "o", "--frames", 10**9]
    assert "--frames: must be in" in cli(capsys, *argv)
    assert "fps: must be <=" in cli(capsys, "node", "--launch", _launch(tmp_path, small_sensor, fps=1e9))


def test_a_huge_png_is_refused_from_its_header(tmp_path, capture, monkeypatch):
    import struct
    import zlib

    from dds_model.base.errors import ConfigError
    from dds_model.data import io

    cap = copy_capture(capture, tmp_path / "cap")
    ihdr = struct.pack(">IIBBBBB", 20000, 20000, 16, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    head = io.PNG_SIGNATURE + struct.pack(">I", len(ihdr)) + chunk + struct.pack(">I", zlib.crc32(chunk))
    (cap / "depth" / "000000.png").write_bytes(head + b"\0" * 64)  # the rest would decode to 800 MB
    monkeypatch.setattr(io.cv2, "imread", lambda *a: pytest.fail("decoded before its size was checked"))
    with pytest.raises(ConfigError, match=r"is 20000 x 20000 \(PNG header\), expected 160 x 120"):
        io.read_capture(cap).depth_mm(0)


# ------------------------------------------------------------------- SIGTERM, stale temporaries (8)


def _temporaries(folder, name):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(f".{name}.") and ".dds-tmp" in p.name)


def _started(proc, ready, timeout_s=90.0):
    deadline = time.monotonic() + timeout_s
    while not ready() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    if not ready():
        proc.kill()
        pytest.fail(f"never got ready: {proc.communicate()}")


def test_sigterm_and_sigkill_of_simulate_leave_nothing_after_the_next_run(tmp_path, small_sensor):
    from dds_model.cli import main

    out = tmp_path / "out"
    argv = [sys.executable, "-m", "dds_model.cli", "simulate", "--sensor", str(small_sensor), "--scene",
            str(WALL_SCENE), "--out", str(out), "--frames", "500"]  # fmt: skip
    for signum in (signal.SIGTERM, signal.SIGKILL):
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _started(proc, lambda: _temporaries(tmp_path, "out"))  # mid-capture: its temporary folder exists
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=60)
        if signum == signal.SIGTERM:
            assert proc.returncode == 128 + signum and "interrupted (SIGTERM)" in err and "Traceback" not in err, err
            assert list(tmp_path.iterdir()) == []
        else:
            assert proc.returncode == -signum and len(_temporaries(tmp_path, "out")) == 1  # what SIGKILL leaves
    old = os.umask(0o022)
    try:
        assert main(["simulate", "--sensor", str(small_sensor), "--scene", str(WALL_SCENE), "--out", str(out)]) == 0
    finally:
        os.umask(old)
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # the killed run's temporary is gone
    modes = {stat.S_IMODE(p.stat().st_mode) for p in [out, *out.rglob("*")]}  # 11: the umask, not mkdtemp's 0700
    assert modes == {0o755, 0o644}, modes


def test_sigterm_of_train_is_one_line_and_leaves_no_checkpoint(tmp_path, capture, small_sensor):
    ckpt = tmp_path / "c.pt"
    argv = [sys.executable, "-m", "dds_model.cli", "train", str(capture), "--sensor", str(small_sensor), "--params",
            "xi", "--out", str(ckpt), "--epochs", "50", "--heldout-every", "0"]  # fmt: skip
    log = tmp_path / "err.txt"
    with open(log, "w") as fh:
        proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=fh, text=True)
        _started(proc, lambda: "nominal:" in log.read_text())  # training has begun
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=60)
    err = log.read_text()
    assert proc.returncode == 128 + signal.SIGTERM and "dds: interrupted (SIGTERM)" in err and "Traceback" not in err
    assert _temporaries(tmp_path, "c.pt") == [] and _temporaries(tmp_path, "c.sensor.yaml") == []


def test_atomic_write_removes_a_killed_writers_temporary_and_keeps_a_live_ones(tmp_path):
    import fcntl

    from dds_model.base.atomic import atomic_write

    dest = tmp_path / "bench.json"
    stale, live = tmp_path / ".bench.json.0123456789ab.dds-tmp.json", tmp_path / ".bench.json.ba9876543210.dds-tmp.json"
    stale.write_text("killed")
    live.write_text("running")
    with open(live) as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # another process writing it now (a separate open file description)
        atomic_write(dest, lambda tmp: tmp.write_text("{}"))
        assert not stale.exists() and live.exists() and dest.read_text() == "{}"


def test_stereo_eval_writes_all_three_files_or_none(tmp_path, capsys, monkeypatch):
    from dds_model.studies import stereo_eval

    out = tmp_path / "se"
    out.mkdir()
    (out / "stereo_eval.md").write_text("an earlier run")
    line = cli(capsys, "stereo-eval", "--out", out, "--pairs", "tsukuba", "--repeats", "1")
    assert "--overwrite" in line and (out / "stereo_eval.md").read_text() == "an earlier run"
    (out / "mine.txt").write_text("not ours")
    assert "mine.txt" in cli(capsys, "stereo-eval", "--out", out, "--pairs", "tsukuba", "--repeats", "1", "--overwrite")

    def figure_fails(*args):
        raise OSError(28, "No space left on device")  # the last of the three files

    monkeypatch.setattr(stereo_eval, "disparity_figure", lambda *a: __import__("numpy").zeros((4, 4, 3), "uint8"))
    monkeypatch.setattr(stereo_eval.cv2, "imwrite", figure_fails)
    monkeypatch.setattr(stereo_eval, "evaluate", lambda pairs, methods, repeats: ({}, {}))
    monkeypatch.setattr(stereo_eval, "markdown_table", lambda result: "table")
    fresh = tmp_path / "fresh"
    assert "No space left" in cli(capsys, "stereo-eval", "--out", fresh, "--pairs", "tsukuba", "--repeats", "1")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["se"]  # no half-written folder, no temporary


# --------------------------------------------------------------------------------- finite and ordered (10)


def test_training_refuses_data_without_valid_depth(tmp_path, capsys, capture, small_sensor):
    zeros = copy_capture(capture, tmp_path / "zeros", edit_depth=lambda d: d * 0)
    line = cli(capsys, "train", zeros, "--sensor", small_sensor, "--params", "xi", "--out", tmp_path / "c.pt")
    assert "no pixel of any frame has a depth" in line and not (tmp_path / "c.pt").exists()


def test_export_refuses_non_finite_weights(tmp_path, capsys, small_sensor):
    import torch

    from dds_model.config import load_sensor
    from dds_model.data.checkpoint import save_checkpoint
    from dds_model.sim.pipeline import DDSPipeline

    pipe = DDSPipeline(load_sensor(sensor_with(tmp_path, small_sensor, postprocess__kind="conv")))
    with torch.no_grad():
        next(p for p in pipe.parameters() if p.dim() == 4).fill_(float("nan"))
    ckpt = save_checkpoint(tmp_path / "nan.pt", pipe, {})
    assert "NaN or inf" in cli(capsys, "export", ckpt, "--out", tmp_path / "nan.onnx")
    assert not (tmp_path / "nan.onnx").exists()


@pytest.mark.parametrize(
    ("kind", "text", "needle"),
    [
        ("scene", "objects: [{name: s, primitive: sphere, size: [1.0e+300]}]", "objects[0].size: every entry"),
        (
            "scene",
            "objects: [{name: p, primitive: plane, size: [1, 1], pose: {translation: [0, 0, 1.0e+300]}}]",
            "pose.translation: every entry",
        ),  # fmt: skip
        (
            "scene",
            "objects: [{name: p, primitive: plane, size: [1, 1], pose: {translation: [0, 0, 10000000000000"
            "00000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000"
            "000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000000"
            "0000000000000000000000000000000000000000000000000000000000000000000000000000000000000]}}]",
            "pose.translation: every entry",
        ),  # fmt: skip
        ("scene", "objects: [{name: a, primitive: plane, size: [1, 1], size: [2, 2]}]", "duplicate key 'size'"),
        ("sensor", "name: a\nname: b\n", "duplicate key 'name'"),
        ("launch", "trajectory: {kind: orbit, centre_m: [0, 0, 1], radius_m: 1.0e+300, period_s: 10}", "radius_m"),
    ],
)
def test_huge_values_and_duplicate_keys_are_refused(tmp_path, small_sensor, kind, text, needle):
    from dds_model.base.errors import ConfigError
    from dds_model.config import load_scene, load_sensor
    from dds_node.launch import load_launch

    path = tmp_path / f"{kind}.yaml"
    if kind == "launch":
        text = f"sensor: {small_sensor}\nscene: {WALL_SCENE}\nfps: 5\n{text}\n"
    path.write_text(text + "\n")
    with pytest.raises(ConfigError, match=re.escape(needle)):
        {"sensor": load_sensor, "scene": load_scene, "launch": load_launch}[kind](path)


@pytest.mark.parametrize("rows", [["0,5", "1,5"], ["0,5", "2,3"], ["1,5", "1,6"], ["0,5", "0,6"]])
def test_frames_and_stamps_must_increase(tmp_path, rows):
    from dds_model.base.errors import ConfigError
    from dds_model.data.io import FRAMES_HEADER, read_frames_csv

    path = tmp_path / "frames.csv"
    path.write_text("\n".join([",".join(FRAMES_HEADER)] + [f"{r},depth/x.png,0,0,0,0,0,0,1" for r in rows]) + "\n")
    with pytest.raises(ConfigError, match=r"line 3: .*both must increase"):
        read_frames_csv(path)


# ------------------------------------------------------------------- umask, MCAP limits, mesh paths (11)


def test_checkpoints_and_sensor_files_follow_the_umask(tmp_path, small_sensor):
    from dds_model.config import load_sensor, save_sensor

    old = os.umask(0o027)
    try:
        save_sensor(load_sensor(small_sensor), tmp_path / "s.yaml")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "s.yaml").stat().st_mode) == 0o640


@pytest.mark.parametrize("limit", [{"max_bytes": 150_000}, {"max_duration_s": 0.3}])
def test_an_mcap_limit_finishes_the_recording(tmp_path, capsys, small_sensor, limit):
    from dds_model.cli import main

    mcap = {"path": "rec.mcap", "chunk_size_bytes": 20_000, **limit}
    launch = _launch(tmp_path, small_sensor, fps=20, max_frames=200,
                     outputs={"zenoh": {"enabled": False}, "pointcloud": True, "mcap": mcap})  # fmt: skip
    assert main(["node", "--launch", str(launch)]) == 0
    assert "recording stopped" in capsys.readouterr().out
    rec = tmp_path / "rec.mcap"
    with open(rec, "rb") as fh:
        reader = make_reader(fh)
        stats = reader.get_summary().statistics  # a finished file: summary and footer
        stamps = [m.log_time for _, _, m in reader.iter_messages()]
    assert 2 <= stats.message_count < 200 * 5
    if "max_bytes" in limit:
        assert rec.stat().st_size <= limit["max_bytes"]
    else:
        assert (max(stamps) - min(stamps)) * 1e-9 <= limit["max_duration_s"]


def test_mesh_errors_do_not_tell_whether_a_file_exists(tmp_path, capsys, small_sensor):
    exists, missing = tmp_path / "outside" / "secret.txt", tmp_path / "outside" / "nothing.ply"
    exists.parent.mkdir()
    exists.write_text("not a mesh")
    lines = []
    for target in (exists, missing):
        scene = tmp_path / "scenes" / "scene.yaml"
        scene.parent.mkdir(exist_ok=True)
        scene.write_text(yaml.safe_dump({"objects": [{"name": "m", "mesh": str(target)}]}))
        line = cli(capsys, "simulate", "--sensor", small_sensor, "--scene", scene, "--out", tmp_path / "o")
        lines.append(line.replace(str(target), "PATH"))
    assert lines[0] == lines[1] and "cannot read mesh" in lines[0], lines


# ---------------------------------------------------------------------------------------------------- fuzz

FUZZ = r"""
import copy, json, random, resource, shutil, signal, sys, time, traceback
from pathlib import Path
import yaml
from dds_model.config import load_scene, load_sensor
from dds_model.base.errors import DDSError
from dds_node.launch import load_launch

CASE_S = 5  # a case taking longer is a hang
vm_kib = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmSize:"))
resource.setrlimit(resource.RLIMIT_AS, ((vm_kib + (1 << 20)) << 10,) * 2)  # 1 GiB above what the imports took
root, work, seed, cases = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
for sub in ("configs", "launch"):  # mutated files sit beside copies of the presets (their relative paths hold)
    shutil.copytree(root / sub, work / sub)
presets = {kind: sorted((work / sub).glob("*.yaml"))
           for kind, sub in (("sensor", "configs/sensors"), ("scene", "configs/scenes"), ("launch", "launch"))}
loaders = {"sensor": load_sensor, "scene": load_scene, "launch": load_launch}
HOSTILE = [None, True, 0, -1, 1e-300, 1e300, -1e300, float("nan"), float("inf"), 10**400, 2**63, "", "x" * 5000,
           "../../../etc/passwd", "/dev/zero", [], [1.0] * 3, [[[[]]]], {}, {"a": 1}, [0.5, 0.5], 1e9, 65535, -0.0]

def leaves(node, path=()):
    yield path
    if isinstance(node, dict):
        for k, v in node.items():
            yield from leaves(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from leaves(v, path + (i,))

def mutate(doc, rng):
    doc = copy.deepcopy(doc)
    for _ in range(rng.randint(1, 3)):
        paths = [p for p in leaves(doc) if p]
        if not paths:
            return rng.choice(HOSTILE)
        path = rng.choice(paths)
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        op = rng.random()
        if op < 0.6:
            parent[path[-1]] = copy.deepcopy(rng.choice(HOSTILE))
        elif op < 0.75 and isinstance(parent, dict):
            del parent[path[-1]]
        elif op < 0.9 and isinstance(parent, dict):
            parent[rng.choice(["extra", "x" * 300, 7])] = rng.choice(HOSTILE)
        else:
            value = parent[path[-1]]
            if isinstance(value, int | float) and not isinstance(value, bool):
                parent[path[-1]] = value * rng.choice([-1, 0, 1e-12, 1e12, 10**30])
    return doc

def alarm(signum, frame):
    raise TimeoutError("case over its time")

signal.signal(signal.SIGALRM, alarm)
rng = random.Random(seed)
failures, worst = [], 0.0
for case in range(cases):
    kind = ("sensor", "scene", "launch")[case % 3]
    preset = rng.choice(presets[kind])
    path = preset.parent / f"fuzz_{case}.yaml"
    text = preset.read_text()
    if rng.random() < 0.15:  # the text itself: cut, a byte flipped, another encoding
        data = bytearray(text.encode())
        choice = rng.random()
        if choice < 0.4:
            data = data[: rng.randrange(len(data))]
        elif choice < 0.8:
            data[rng.randrange(len(data))] = rng.randrange(256)
        else:
            data = bytearray(text.encode("utf-16"))
        path.write_bytes(bytes(data))
    else:
        path.write_text(yaml.safe_dump(mutate(yaml.safe_load(text), rng), allow_unicode=True))
    t0 = time.monotonic()
    signal.alarm(CASE_S)
    try:
        loaders[kind](path)
    except DDSError as exc:
        if "\n" in str(exc) or len(str(exc)) > 2000:
            failures.append((case, kind, "long message", str(exc)[:300]))
    except BaseException as exc:  # noqa: BLE001
        failures.append((case, kind, type(exc).__name__, traceback.format_exc()[-600:]))
    finally:
        signal.alarm(0)
        path.unlink()
    worst = max(worst, time.monotonic() - t0)
print(json.dumps({"failures": failures, "worst_s": worst,
                  "grew_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def test_fuzzed_presets_never_crash_blow_up_or_hang(tmp_path):
    import json

    r = subprocess.run([sys.executable, "-c", FUZZ, str(ROOT), str(tmp_path), "1414", "300"], capture_output=True,
                       text=True, cwd=ROOT, timeout=240)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.splitlines()[-1])
    assert got["failures"] == [], got["failures"][:5]
    assert got["worst_s"] < 5


# --------------------------------------------------------------------------- a stalled subscriber (4)


def test_a_stalled_subscriber_leaves_the_other_clients_gaps_within_two_periods(tmp_path, small_sensor):
    import threading

    import zenoh

    from dds_node.client.rs_context import client_config
    from tests.node.test_node_e2e import free_port, running

    fps, watch_s = 4.0, 6.0
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # loopback only; client_config turns scouting off
    launch = tmp_path / "launch.yaml"
    launch.write_text(yaml.safe_dump({
        "sensor": str(small_sensor), "scene": str(WALL_SCENE), "fps": fps, "status_period_s": 0.5,
        "trajectory": {"kind": "static"}, "outputs": {"zenoh": {"endpoint": endpoint}, "pointcloud": True},
    }))  # fmt: skip
    arrivals: list[float] = []
    release = threading.Event()
    with running(launch, tmp_path / "node.log") as node:
        small_buffer = client_config(endpoint)
        small_buffer.insert_json5("transport/link/tcp/so_rcvbuf", "8192")  # so a stalled reader fills it in a second
        good, stalled = zenoh.open(client_config(endpoint)), zenoh.open(small_buffer)
        try:
            good.declare_subscriber("camera/depth/image_rect_raw", lambda s: arrivals.append(time.monotonic()))
            # Called on the session's own receive thread (indirect=False): while it waits, nothing this peer is
            # sent is read, its socket fills and the node's queue towards it with it.
            handler = zenoh.handlers.Callback(lambda s: release.wait(120), indirect=False)
            stalled.declare_subscriber("**", handler)
            deadline = time.monotonic() + 120
            while len(arrivals) < 3 and time.monotonic() < deadline:
                time.sleep(0.1)
            assert len(arrivals) >= 3, node.output()[-2000:]
            t0 = time.monotonic()
            time.sleep(watch_s)
            seen = [t for t in arrivals if t >= t0]
        finally:
            release.set()
            stalled.close()
            good.close()
    gaps = [b - a for a, b in zip(seen, seen[1:], strict=False)]
    assert len(seen) >= watch_s * fps / 2 and max(gaps) <= 2 / fps, (len(seen), max(gaps, default=None))


def test_diagnose_writes_through_an_atomic_folder_and_removes_a_killed_runs_temporary(tmp_path):
    """Item 8 for diagnose: its report folder is written by atomic_folder, so a SIGKILLed run's hidden temporary
    (no live lock) is removed by the next run on the same destination, and a failing write leaves nothing."""
    from dds_model.config import load_sensor
    from dds_model.diagnosis.diagnose import _write
    from tests.conftest import KINECT_PAPER

    out = tmp_path / "report"
    stale = tmp_path / ".report.0123456789ab.dds-tmp"
    stale.mkdir()
    (stale / "diagnosis.json").write_text("{}")  # what a killed run left
    sensor = load_sensor(KINECT_PAPER)
    _write(out, {"cause": "none"}, sensor, lambda d: (d / "report.md").write_text("# r\n"))
    assert not stale.exists()
    assert sorted(p.name for p in out.iterdir()) == ["diagnosis.json", "report.md", "sensor_extended.yaml"]
    other = tmp_path / "other"

    def broken(d):
        raise OSError("disk full")

    with pytest.raises(OSError):
        _write(other, {"cause": "none"}, sensor, broken)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]
