"""A ``bind`` shim that keeps every socket of a process on loopback (issue 27, item 7).

Cyclone DDS binds its two receive sockets to the wildcard address whatever its configuration (its UDP transport
hard-wires INADDR_ANY; eclipse-cyclonedds #1923, #2090), so a node with ``outputs.ros2`` would accept UDP from any
host. The Cyclone DDS participant therefore runs in a child process (``ros2dds_child``) started with this shim in
``LD_PRELOAD``: a ``bind`` to 0.0.0.0 (or ::) becomes a bind to 127.0.0.1 (or ::1), same port; every other bind is
passed on unchanged. The C source is compiled with the system's C compiler at first use into a per-user cache
(``$XDG_CACHE_HOME/dds``, default ``~/.cache/dds``), keyed by the source's hash, written atomically.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

from dds_model.base.errors import DDSError

SOURCE = r"""
#define _GNU_SOURCE
#include <dlfcn.h>
#include <netinet/in.h>
#include <string.h>
#include <sys/socket.h>

typedef int (*bind_fn)(int, const struct sockaddr *, socklen_t);

int bind(int fd, const struct sockaddr *addr, socklen_t len) {
    static bind_fn real_bind;
    if (!real_bind) real_bind = (bind_fn)dlsym(RTLD_NEXT, "bind");
    if (addr && addr->sa_family == AF_INET && len >= (socklen_t)sizeof(struct sockaddr_in)) {
        struct sockaddr_in in4;
        memcpy(&in4, addr, sizeof in4);
        if (in4.sin_addr.s_addr == htonl(INADDR_ANY)) {
            in4.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
            return real_bind(fd, (const struct sockaddr *)&in4, sizeof in4);
        }
    } else if (addr && addr->sa_family == AF_INET6 && len >= (socklen_t)sizeof(struct sockaddr_in6)) {
        struct sockaddr_in6 in6;
        memcpy(&in6, addr, sizeof in6);
        if (memcmp(&in6.sin6_addr, &in6addr_any, sizeof in6addr_any) == 0) {
            in6.sin6_addr = in6addr_loopback;
            return real_bind(fd, (const struct sockaddr *)&in6, sizeof in6);
        }
    }
    return real_bind(fd, addr, len);
}
"""


def cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "dds"


def shim_library() -> Path:
    """The compiled shim (built on first use).

    Raises:
        DDSError: no C compiler, or the build failed (the node cannot keep ROS 2 DDS on loopback without it).
    """
    digest = hashlib.sha256(SOURCE.encode()).hexdigest()[:16]
    lib = cache_dir() / f"bind_loopback-{digest}.so"
    if lib.is_file():
        return lib
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        raise DDSError("outputs.ros2: no C compiler (cc / gcc) to build the loopback bind shim; install one, or set "
                       "outputs.ros2.allow_remote: true")  # fmt: skip
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        src, out = Path(tmp) / "shim.c", Path(tmp) / "shim.so"
        src.write_text(SOURCE)
        r = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(out), str(src), "-ldl"], capture_output=True,
                           text=True)  # fmt: skip
        if r.returncode != 0:
            raise DDSError(f"outputs.ros2: building the loopback bind shim failed: {' '.join(r.stderr.split())[:200]}")
        os.replace(out, lib)  # atomic: a concurrent build leaves one whole library
    return lib
