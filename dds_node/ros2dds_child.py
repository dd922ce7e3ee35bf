"""The node's ROS 2 DDS participant (Cyclone DDS) in a child process (``python -m dds_node.ros2dds_child``), started by
``Ros2DdsProcess`` with the loopback bind shim preloaded (``bind_shim``) unless ``allow_remote``.

Protocol, over the child's stdin / stdout, in ``multiprocessing.connection`` frames: the parent sends a JSON header
(``{"op": "init", "domain_id", "peers", "loopback", "node_namespace"}``, ``{"op": "topic", "topic", "typename",
"qos": [reliable, transient_local, depth]}``, ``{"op": "write", "topic", "stamp_ns"}`` followed by one frame of CDR
bytes, ``{"op": "close"}``); the child answers ``init`` and ``close`` with ``{"ok": true, ...}`` or
``{"error": "..."}``. The child ends when its stdin closes (the parent died) or at ``close``; it also dies with its
parent (PDEATHSIG).
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
from multiprocessing.connection import Connection

PR_SET_PDEATHSIG = 1
CHILD_START_TIMEOUT_S = 60.0  # importing cyclonedds and creating the participant, on a loaded machine


def _send(conn: Connection, msg: dict) -> None:
    conn.send_bytes(json.dumps(msg).encode())


def serve(conn_in: Connection, conn_out: Connection) -> int:
    from cyclonedds.core import DDSException

    from dds_node.ros2dds import Ros2DdsWriter
    from dds_node.transport import TopicQos

    writer = None
    while True:
        try:
            msg = json.loads(conn_in.recv_bytes())
        except EOFError:
            break
        op = msg.get("op")
        try:
            if op == "init":
                writer = Ros2DdsWriter(msg["domain_id"], tuple(msg["peers"]), loopback=msg["loopback"],
                                       node_namespace=msg.get("node_namespace", "/"))  # fmt: skip
                _send(conn_out, {"ok": True, "pid": os.getpid()})
            elif op == "topic":
                writer.add_topic(msg["topic"], msg["typename"], TopicQos(*msg["qos"]))
            elif op == "write":
                writer.write(msg["topic"], conn_in.recv_bytes(), msg["stamp_ns"])
            elif op == "close":
                dropped = writer.dropped if writer is not None else 0
                if writer is not None:
                    writer.close()
                _send(conn_out, {"ok": True, "dropped": dropped})
                return 0
        except DDSException as exc:
            _send(conn_out, {"error": " ".join(str(exc).split())[:200]})
            return 1
    if writer is not None:
        writer.close()
    return 0


def main() -> int:
    try:
        ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent's Ctrl-C: it closes us in order
    conn_in = Connection(os.dup(sys.stdin.fileno()), writable=False)
    conn_out = Connection(os.dup(sys.stdout.fileno()), readable=False)
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())  # a stray print goes to stderr, not into the protocol
    return serve(conn_in, conn_out)


class Ros2DdsProcess:
    """``ros2dds.Ros2DdsWriter``'s interface, the participant living in a child process (see the module doc).

    Args:
        domain_id, peers, loopback: as Ros2DdsWriter; with ``loopback`` the child's binds are forced to loopback.
    Raises:
        DDSError: the shim cannot be built, or the child cannot create the participant (its one-line reason).
    """

    def __init__(self, domain_id: int, peers: tuple[str, ...], *, loopback: bool = True, node_namespace: str = "/"):
        from dds_model.base.errors import DDSError
        from dds_node.bind_shim import shim_library

        env = dict(os.environ)
        if loopback:
            env["LD_PRELOAD"] = " ".join(p for p in (str(shim_library()), env.get("LD_PRELOAD", "")) if p)
        self.proc = subprocess.Popen([sys.executable, "-m", "dds_node.ros2dds_child"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env)  # fmt: skip
        self.conn_out = Connection(os.dup(self.proc.stdin.fileno()), readable=False)
        self.conn_in = Connection(os.dup(self.proc.stdout.fileno()), writable=False)
        self.dropped = 0
        _send(self.conn_out, {"op": "init", "domain_id": domain_id, "peers": list(peers), "loopback": loopback,
                              "node_namespace": node_namespace})  # fmt: skip
        reply = self._reply(CHILD_START_TIMEOUT_S)
        if "error" in reply:
            self.close()
            raise DDSError(f"cannot join ROS 2 DDS domain {domain_id}: {reply['error']}")
        self.pid = reply["pid"]

    def _reply(self, timeout_s: float) -> dict:
        try:
            if self.conn_in.poll(timeout_s):
                return json.loads(self.conn_in.recv_bytes())
        except (EOFError, OSError):
            pass
        return {"error": f"the ROS 2 DDS child process ended (exit {self.proc.poll()})"}

    def add_topic(self, topic: str, typename: str, qos) -> None:
        _send(self.conn_out, {"op": "topic", "topic": topic, "typename": typename,
                              "qos": [qos.reliable, qos.transient_local, qos.depth]})  # fmt: skip

    def write(self, topic: str, cdr: bytes, stamp_ns: int) -> None:
        _send(self.conn_out, {"op": "write", "topic": topic, "stamp_ns": int(stamp_ns)})
        self.conn_out.send_bytes(cdr)

    def close(self) -> None:
        """Delete the participant (readers see its writers go) and end the child (idempotent)."""
        if self.proc.poll() is None:
            try:
                _send(self.conn_out, {"op": "close"})
                self.dropped = self._reply(10.0).get("dropped", self.dropped)
            except OSError:
                pass
        for c in (self.conn_out, self.conn_in):
            c.close()
        for f in (self.proc.stdin, self.proc.stdout):
            f.close()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


if __name__ == "__main__":
    sys.exit(main())
