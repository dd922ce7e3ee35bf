"""Issue 27, item 3: Ray fails fast and leaves nothing: an address nothing answers on, a ``ray://`` or a remote
address is one line in seconds; SIGTERM during Ray's start-up exits 143 with nothing left (no output folder, no
temporary folder, no Ray process); a run's private temporary folder and processes are gone when it returns."""

from __future__ import annotations

import glob
import os
import signal
import subprocess
import sys
import time

import pytest

from tests.conftest import ROOT, free_port
from tests.test_robust import cli
from tests.test_robust_errors import render_dataset_argv

TEMP_GLOB = "/tmp/dds-ray-*"


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return render_dataset_argv(tmp_path_factory.mktemp("ray"), 1)


def ray_processes(temps) -> list[int]:
    """Live processes whose command line names one of the temporary folders ``temps``."""
    pids = []
    for d in glob.glob("/proc/[0-9]*"):
        try:
            with open(f"{d}/cmdline", "rb") as fh:
                cmd = fh.read().decode(errors="replace")
            with open(f"{d}/stat") as fh:
                if fh.read().rsplit(")", 1)[1].split()[0] == "Z":
                    continue
        except OSError:
            continue
        if any(t in cmd for t in temps):
            pids.append(int(d.rsplit("/", 1)[1]))
    return pids


@pytest.mark.parametrize("address, needle", [
    (None, "no Ray cluster answers there"),
    ("ray://127.0.0.1:10001", "ray:// (Ray Client) is not supported"),
    ("10.11.12.13:6379", "only a cluster on this machine"),
    ("127.0.0.1", "expected HOST:PORT"),
])  # fmt: skip
def test_a_bad_address_is_one_line_and_leaves_nothing(tmp_path, capsys, small, address, needle):
    address = address or f"127.0.0.1:{free_port()}"
    line = cli(capsys, *small, "--address", address, "--out", tmp_path / "ds")
    assert needle in line and address in line, line
    assert list(tmp_path.iterdir()) == []


def test_a_run_removes_its_temporary_folder_and_processes(tmp_path, small):
    before = set(glob.glob(TEMP_GLOB))
    proc = subprocess.Popen([sys.executable, "-m", "dds_model.cli", *small, "--out", str(tmp_path / "ds")], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    temps: set[str] = set()
    while proc.poll() is None:  # the folder's name, seen while it exists
        temps |= set(glob.glob(TEMP_GLOB)) - before
        time.sleep(0.2)
    out, err = proc.communicate()
    assert proc.returncode == 0, err[-2000:]
    assert temps, "no private Ray temporary folder was used"
    assert [t for t in temps if os.path.exists(t)] == []
    assert ray_processes(temps) == []
    assert (tmp_path / "ds" / "manifest.json").is_file()


def test_sigterm_during_ray_start_up_exits_143_and_leaves_nothing(tmp_path, small):
    before = set(glob.glob(TEMP_GLOB))
    proc = subprocess.Popen([sys.executable, "-m", "dds_model.cli", *small, "--out", str(tmp_path / "ds")], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 300
    temps: set[str] = set()
    while not temps and proc.poll() is None and time.monotonic() < deadline:
        temps = set(glob.glob(TEMP_GLOB)) - before
        time.sleep(0.05)
    assert temps, f"Ray did not start: {proc.communicate()}"
    for t in temps:
        assert os.stat(t).st_mode & 0o777 == 0o700  # private, not /tmp/ray's 0777
    time.sleep(1.0)  # inside ray.init: its servers are starting
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 128 + signal.SIGTERM, (proc.returncode, err[-3000:])
    lines = err.strip().splitlines()
    assert lines[-1] == "dds: interrupted (SIGTERM)" and "Traceback" not in err, err[-3000:]
    assert not (tmp_path / "ds").exists()
    assert [t for t in temps if os.path.exists(t)] == []
    assert ray_processes(temps) == []


def test_the_next_start_removes_a_killed_runs_temporary_folder():
    from dds_model.dataset.ray_start import TEMP_PREFIX, TEMP_ROOT, clean_stale_temps

    def folder(tag):
        path = os.path.join(TEMP_ROOT, f"{TEMP_PREFIX}{tag}{os.urandom(4).hex()}")
        os.makedirs(os.path.join(path, "r"), 0o700)
        return path

    stale, held = folder("killed"), folder("live")  # a SIGKILL-ed run's (its lock went with it), a live run's
    code = "import fcntl, os, sys, time; fcntl.flock(os.open(sys.argv[1], os.O_RDONLY), fcntl.LOCK_EX); print(1, " \
        "flush=True); time.sleep(120)"  # fmt: skip
    live = subprocess.Popen([sys.executable, "-c", code, held], stdout=subprocess.PIPE, text=True)
    try:
        assert live.stdout.readline().strip() == "1"
        removed = clean_stale_temps()
        assert stale in removed and not os.path.exists(stale)
        assert os.path.isdir(held)
    finally:
        live.kill()
        live.wait()
    assert held in clean_stale_temps() and not os.path.exists(held)
