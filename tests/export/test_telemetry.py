"""onnxruntime's telemetry stays off wherever the project creates a session.

onnxruntime, once imported, writes a device id and an event queue under ~/.cache/Microsoft and looks up its telemetry
host through the machine's resolver unless ORT_DISABLE_TELEMETRY=1 was set before the import; ``dds_model`` sets it
on import, and ``dds_export`` and ``dds_node`` import ``dds_model`` first. The session runs in a child process with its
own HOME, inside a network namespace (``unshare -n -m``: only loopback, /etc/resolv.conf bind-mounted to point at
127.0.0.1) where a UDP listener on 127.0.0.1:53 records every DNS query. CI runs as root; without root the namespace
cannot be made and only the cache check runs (said in the assertion message).
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# The child: a DNS listener on 127.0.0.1:53 (when it may bind it), then an onnxruntime session of a one-node graph made
# the way the given import line makes it, run, and a few seconds for anything queued to go out.
CHILD = textwrap.dedent(
    """
    import socket, sys, threading, time
    queries = []
    try:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", 53))
        sock.settimeout(0.1)
    except OSError:
        sock = None
    done = threading.Event()
    def listen():
        while sock is not None and not done.is_set():
            try:
                queries.append(sock.recvfrom(4096)[0])
            except socket.timeout:
                pass
    threading.Thread(target=listen, daemon=True).start()
    import numpy as np
    import onnx.helper as h
    {imports}
    x = h.make_tensor_value_info("x", 1, [1])
    y = h.make_tensor_value_info("y", 1, [1])
    graph = h.make_graph([h.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    model = h.make_model(graph, opset_imports=[h.make_opsetid("", 17)]).SerializeToString()
    {session}
    session.run(None, {{"x": np.ones(1, np.float32)}})
    time.sleep(2.0)
    done.set()
    print("listening" if sock is not None else "not-listening", len(queries))
    """
)

PROJECT = dict(
    imports="from dds_export.ort_backend import ort, session_options",
    session='session = ort.InferenceSession(model, session_options(), providers=["CPUExecutionProvider"])',
)
# onnxruntime alone, without the project: what the cache check must see.
PLAIN = dict(imports="import onnxruntime as ort", session="session = ort.InferenceSession(model)")


def run_child(tmp_path: Path, code: str, namespace: bool) -> tuple[str, Path]:
    home = tmp_path / "home"
    home.mkdir()
    script = tmp_path / "child.py"
    script.write_text(code)
    # Without CI: onnxruntime writes no cache when CI is set (as on the CI machine), which would blind the control.
    env = {k: v for k, v in os.environ.items() if k not in ("ORT_DISABLE_TELEMETRY", "CI")}
    env.update(HOME=str(home), PYTHONPATH=str(ROOT))
    cmd = [sys.executable, str(script)]
    if namespace:
        resolv = tmp_path / "resolv.conf"
        resolv.write_text("nameserver 127.0.0.1\n")
        inner = f"ip link set lo up && mount --bind {resolv} /etc/resolv.conf && exec {sys.executable} {script}"
        cmd = ["unshare", "-n", "-m", "sh", "-c", inner]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip().splitlines()[-1], home


def test_project_sessions_send_no_dns_query_and_write_no_cache(tmp_path):
    namespace = os.geteuid() == 0
    line, home = run_child(tmp_path, CHILD.format(**PROJECT), namespace)
    state, queries = line.split()
    assert not (home / ".cache" / "Microsoft").exists(), sorted(str(p) for p in home.rglob("*"))
    if namespace:
        assert state == "listening", "the DNS listener could not bind 127.0.0.1:53 in the namespace"
        assert int(queries) == 0, f"{queries} DNS queries from an onnxruntime session the project made"


def test_the_cache_check_sees_plain_onnxruntime(tmp_path):
    """The check above can fail: onnxruntime imported without the project writes its cache."""
    _, home = run_child(tmp_path, CHILD.format(**PLAIN), namespace=False)
    assert (home / ".cache" / "Microsoft").exists(), "onnxruntime wrote no cache: the telemetry check would be blind"


@pytest.mark.parametrize("package", ["dds_export", "dds_node", "dds_model"])
def test_every_package_switches_telemetry_off_on_import(package):
    env = {k: v for k, v in os.environ.items() if k != "ORT_DISABLE_TELEMETRY"}
    code = f"import os, {package}; print(os.environ.get('ORT_DISABLE_TELEMETRY'))"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert out.stdout.strip() == "1", out.stderr[-1000:]


def test_a_session_after_an_earlier_onnxruntime_import_warns():
    """Imported before the project, onnxruntime has telemetry on already: the project's session options say so."""
    env = {k: v for k, v in os.environ.items() if k != "ORT_DISABLE_TELEMETRY"}
    code = "import onnxruntime, warnings; from dds_export.ort_backend import session_options; session_options()"
    out = subprocess.run([sys.executable, "-W", "always", "-c", code], env=env, capture_output=True, text=True,
                         cwd=ROOT, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr[-1000:]
    assert "telemetry is on" in out.stderr
