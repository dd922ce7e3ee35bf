"""Starting Ray for ``dds render-dataset``, and stopping it with nothing left behind (issue 27, item 3).

- ``--address``: only HOST:PORT of a cluster on this machine (127.0.0.0/8, the project's network rule); ``ray://``
  (Ray Client, which needs ``ray[client]``) is refused in one line; nothing answering on HOST:PORT is one line after
  at most ADDRESS_TIMEOUT_S (Ray itself retries for minutes, having rewritten 127.0.0.1 to the network address).
- Ray's temporary folder lies in a private (0700) one made for the command, removed with everything in it when Ray
  stops, instead of the shared, world-writable ``/tmp/ray``. Its name holds TEMP_PREFIX (its processes name it); it is
  flock-ed while Ray runs, so the next start removes the folder a SIGKILL-ed run left (its lock is free).
- SIGTERM / SIGINT during ``ray.init`` are held until it returns (Ray's own SIGTERM handler calls ``sys.exit`` from
  wherever the process is, which inside its C++ start-up aborts with a core dump, exit 134); then the signal is raised
  again under the caller's handler (the CLI's: ``Interrupted``), Ray is shut down, and the command exits 128 + signal
  with nothing left.
"""

from __future__ import annotations

import glob
import ipaddress
import os
import shutil
import signal
import socket
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager

from dds_model.base.atomic import try_lock
from dds_model.base.errors import DDSError
from dds_model.base.extras import require

LOOPBACK = "127.0.0.1"
ADDRESS_TIMEOUT_S = 3.0  # a cluster on this machine answers a TCP connect at once
TEMP_PREFIX = "dds-ray-"
TEMP_ROOT = "/tmp"  # short: Ray's socket paths (AF_UNIX, 107 bytes at most) lie several folders below it


def check_address(address: str) -> str:
    """``address`` as Ray takes it, or DDSError naming it: a ``ray://`` address, a host beyond 127.0.0.0/8, a bad
    port, or nothing listening there within ADDRESS_TIMEOUT_S."""
    if address.startswith("ray://"):
        raise DDSError(f"--address {address}: ray:// (Ray Client) is not supported; give the cluster's HOST:PORT "
                       "(its GCS address, as `ray start --head` prints it)")  # fmt: skip
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise DDSError(f"--address {address}: expected HOST:PORT (the cluster's GCS address)")
    try:
        loopback = ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        loopback = host == "localhost"
    if not loopback:
        raise DDSError(f"--address {address}: only a cluster on this machine (127.0.0.0/8) may be used")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=ADDRESS_TIMEOUT_S):
            pass
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise DDSError(f"--address {address}: no Ray cluster answers there ({why}); start one with `ray start "
                       "--head` or leave --address out for a local instance") from None  # fmt: skip
    return address


def clean_stale_temps() -> list[str]:
    """Remove this user's TEMP_PREFIX folders that no live run holds (a SIGKILL-ed run's). Returns them."""
    removed = []
    for folder in glob.glob(os.path.join(TEMP_ROOT, TEMP_PREFIX + "*")):
        try:
            if os.stat(folder).st_uid != os.getuid():
                continue
        except OSError:
            continue
        fd = try_lock(folder)
        if fd is None:
            continue
        try:
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
        finally:
            os.close(fd)
    return removed


@contextmanager
def _signals_held() -> Iterator[list[int]]:
    """SIGTERM and SIGINT recorded, not raised, inside the block (and Ray kept from installing its own handler)."""
    import ray._private.utils as ray_utils

    got: list[int] = []
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    set_handler = ray_utils.set_sigterm_handler
    for s in previous:
        signal.signal(s, lambda signum, frame: got.append(signum))
    ray_utils.set_sigterm_handler = lambda handler: None
    try:
        yield got
    finally:
        ray_utils.set_sigterm_handler = set_handler
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


@contextmanager
def ray_session(address: str | None, workers: int):
    """Ray connected to ``address``'s cluster, or a local instance of ``workers`` CPUs on 127.0.0.1 (no dashboard, no
    usage statistics, a private temporary folder); shut down, and the folder removed, when the block exits.

    Raises:
        DDSError: a refused ``--address`` (``check_address``).
        whatever the caller's handler raises for a SIGTERM or SIGINT held during the start.
    """
    import logging

    require("dataset", "dds render-dataset (Ray)")
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    if address is not None:
        address = check_address(address)
    else:
        # Ray turns a node IP of 127.0.0.1 into this machine's network address (services.resolve_ip_for_localhost)
        # unless it runs as a single-node instance, which this switch (meant for macOS / Windows) selects; with it,
        # every Ray server listens on 127.0.0.1 only.
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    import ray

    clean_stale_temps()
    # 0700: Ray makes its own folder 0777, so it goes one below. Locked before it gets the name clean_stale_temps
    # looks for; the lock, held while Ray runs, tells a killed run's folder from a live one's.
    fresh = tempfile.mkdtemp(prefix="." + TEMP_PREFIX, dir=TEMP_ROOT)
    lock = try_lock(fresh)
    temp = os.path.join(TEMP_ROOT, os.path.basename(fresh)[1:])
    os.rename(fresh, temp)
    kwargs = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
    try:
        with _signals_held() as got:
            try:
                if address is None:
                    ray.init(num_cpus=workers, _node_ip_address=LOOPBACK, _temp_dir=f"{temp}/r", **kwargs)
                else:
                    ray.init(address=address, **kwargs)
            except ConnectionError as exc:
                raise DDSError(f"--address {address}: {' '.join(str(exc).split())[:200]}") from None
            except Exception as exc:  # noqa: BLE001 - ray.init raises plain Exception on a start-up timeout
                where = "a local Ray instance" if address is None else f"Ray at {address}"
                raise DDSError(f"{where} did not start: {' '.join(str(exc).split())[:200]}") from None
        if got:
            signal.raise_signal(got[0])  # the caller's handler now (the CLI's raises; the default ends the process)
        yield ray
    finally:
        with _signals_held() as late:  # a signal does not cut the clean-up short
            ray.shutdown()
            shutil.rmtree(temp, ignore_errors=True)
            if lock is not None:
                os.close(lock)
        if late:
            signal.raise_signal(late[0])
