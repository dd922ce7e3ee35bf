"""Issue 27, item 7: the loopback bind shim (``dds_node.bind_shim``) turns a wildcard bind into a loopback one and
leaves other binds alone; the node's own sockets are checked with ``ss`` in tests/node/test_node_ros2.py."""

from __future__ import annotations

import os
import subprocess
import sys

from dds_node.bind_shim import shim_library

PROBE = """
import socket
out = []
for family, any_addr in ((socket.AF_INET, "0.0.0.0"), (socket.AF_INET6, "::")):
    for kind in (socket.SOCK_DGRAM, socket.SOCK_STREAM):
        s = socket.socket(family, kind)
        s.bind((any_addr, 0))
        out.append(s.getsockname()[0])
s = socket.socket()
s.bind(("127.0.0.2", 0))
out.append(s.getsockname()[0])
print(" ".join(out))
"""


def test_the_shim_binds_wildcards_to_loopback_only():
    env = {**os.environ, "LD_PRELOAD": str(shim_library())}
    shimmed = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, timeout=60)
    assert shimmed.stdout.split() == ["127.0.0.1", "127.0.0.1", "::1", "::1", "127.0.0.2"], shimmed.stderr
    unshimmed = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}  # make test preloads it for the tests
    plain = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=unshimmed, timeout=60)
    assert plain.stdout.split()[:4] == ["0.0.0.0", "0.0.0.0", "::", "::"]  # what Cyclone's sockets get unshimmed
