"""Outputs written whole or not at all: under a hidden temporary name beside the destination, renamed into place when
complete, with the mode the umask gives (not mkstemp's 0600 / mkdtemp's 0700).

A temporary is named ``.NAME.<random>.dds-tmp`` (a file keeps NAME's suffix after that, for writers that pick a format
by the extension) and holds an exclusive ``flock`` while it is written; the kernel releases the lock when its process
dies, so the next run on the same destination tells a killed run's temporary (lock free: removed) from a live one's.

``check_outputs`` is the other half: a command never writes onto one of its own inputs, and replaces an existing output
only when asked (``--overwrite``); both are checked, with the destination's folder, before any computation.
"""

from __future__ import annotations

import fcntl
import os
import re
import secrets
import shutil
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

from dds_model.base.errors import ConfigError, brief

TEMP_MARK = ".dds-tmp"


def current_umask() -> int:
    mask = os.umask(0o022)  # the only way to read it is to set it
    os.umask(mask)
    return mask


def follow_umask(path: str | Path) -> None:
    """Give ``path`` (a file, or a folder and everything in it) the modes a plain ``open`` / ``mkdir`` would have."""
    mask = current_umask()
    path = Path(path)
    items = [path, *path.rglob("*")] if path.is_dir() and not path.is_symlink() else [path]
    for p in items:
        if not p.is_symlink():
            os.chmod(p, (0o777 if p.is_dir() else 0o666) & ~mask)


def _temporaries(dest: Path) -> Iterator[Path]:
    pattern = re.compile(re.escape(f".{dest.name}.") + r"[0-9a-f]{12}" + re.escape(TEMP_MARK))
    try:
        names = os.listdir(dest.parent)
    except OSError:
        return
    for name in names:
        if pattern.match(name):
            yield dest.parent / name


def try_lock(path: str | Path) -> int | None:
    """An fd holding an exclusive flock on ``path`` (a file or a folder), or None when another live process holds
    it (or ``path`` cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def clean_stale(dest: str | Path) -> list[Path]:
    """Remove the temporaries that killed runs left beside ``dest`` (those whose lock is free). Returns them."""
    removed = []
    for tmp in _temporaries(Path(dest)):
        fd = try_lock(tmp)
        if fd is None:
            continue  # a live run is writing it
        try:
            if tmp.is_dir() and not tmp.is_symlink():
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink(missing_ok=True)
            removed.append(tmp)
        finally:
            os.close(fd)
    return removed


def _temporary_name(dest: Path, suffix: str = "") -> Path:
    return dest.with_name(f".{dest.name}.{secrets.token_hex(6)}{TEMP_MARK}{suffix}")


def atomic_write(path: str | Path, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``path`` (same suffix, so writers that pick a format by the
    extension still work), then rename it to ``path``. On any error the temporary file is removed and nothing changes;
    a killed run's temporary is removed by the next write to ``path``.

    Returns:
        ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(path)
    tmp = _temporary_name(path, path.suffix)
    fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o666)  # the umask applies
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        write(tmp)
        os.chmod(tmp, 0o666 & ~current_umask())  # writers that replace the file get the umask's mode back
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        os.close(fd)
    return path


@contextmanager
def atomic_folder(dest: str | Path, *, overwrite: bool = False, owned: Iterable[str] | None = None) -> Iterator[Path]:
    """A temporary folder beside ``dest`` to write into; renamed onto ``dest`` when the block succeeds, removed when
    it fails (or is interrupted). ``dest`` must not exist, or be an empty folder, unless ``overwrite``: then an
    existing folder is replaced whole, but only if it holds nothing but names in ``owned`` (what the command writes;
    None: anything), so ``--out ~ --overwrite`` cannot delete a home folder.

    Raises:
        ConfigError: naming ``dest`` when it is a file, a non-empty folder without ``overwrite``, or holds files
            the command does not write.
    """
    dest = Path(dest)
    owned = None if owned is None else frozenset(owned)
    check_folder_destination(dest, overwrite, owned)
    dest.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(dest)
    tmp = _temporary_name(dest)
    tmp.mkdir()  # the umask applies
    fd = try_lock(tmp)
    try:
        yield tmp
        follow_umask(tmp)
        check_folder_destination(dest, overwrite, owned)  # something may have appeared there meanwhile
        if dest.is_dir() and any(dest.iterdir()):
            old = _temporary_name(dest)
            os.replace(dest, old)
            os.replace(tmp, dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            if dest.is_dir():
                dest.rmdir()
            os.replace(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if fd is not None:
            os.close(fd)


def check_folder_destination(dest: Path, overwrite: bool, owned: Iterable[str] | None = None) -> None:
    """Raise ConfigError unless ``atomic_folder`` may write ``dest`` (see there)."""
    dest = Path(dest)
    if dest.is_symlink() or (dest.exists() and not dest.is_dir()):
        raise ConfigError(dest, "--out", "exists and is not a folder")
    if not dest.is_dir() or not any(dest.iterdir()):
        return
    if not overwrite:
        raise ConfigError(dest, "--out", "already exists and is not empty; pass --overwrite to replace it")
    if owned is not None:
        foreign = sorted(set(os.listdir(dest)) - set(owned))
        if foreign:
            raise ConfigError(dest, "--out", f"holds {brief(foreign)}, which this command does not write; not "
                              "replaced (give a new or empty folder)")  # fmt: skip


def same_path(a: str | Path, b: str | Path) -> bool:
    """True when ``a`` and ``b`` name the same file (the same path, a symlink or a hard link to it)."""
    a, b = Path(a), Path(b)
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


RELATIONS = ("is the input", "holds the input", "lies inside the input folder")


def _relation(out: Path, inp: Path, folder: bool) -> str | None:
    """How output ``out`` would touch input ``inp`` (one of RELATIONS), or None."""
    if same_path(out, inp):
        return RELATIONS[0]
    if folder and _inside(inp, out):
        return RELATIONS[1]
    if inp.is_dir() and _inside(out, inp):  # a folder read whole (a capture folder): nothing is added to it
        return RELATIONS[2]
    return None


def check_outputs(
    outputs: Iterable[str | Path],
    inputs: Iterable[str | Path],
    *,
    overwrite: bool,
    field: str = "--out",
    folder: bool = False,
    replaceable: Iterable[str | Path] = (),
    owned: Iterable[str] | None = None,
) -> None:
    """Check, before any work, that a command may write ``outputs``.

    Args:
        outputs: every file (or, with ``folder``, the folder) the command will write.
        inputs: every file it reads, and every folder it reads whole (``config.inputs.read_files`` lists those of a
            loaded sensor or scene): none may be an output, nor, with ``folder``, inside one; no output may lie
            inside an input folder. Paths are compared resolved through symlinks (and hard links, for files).
        overwrite: whether an existing output may be replaced (``--overwrite``).
        field: the option named in the messages.
        folder: the outputs are folders.
        replaceable: outputs that may be replaced without ``overwrite`` (``dds train --resume``'s checkpoint).
        owned: with ``folder``, the names the command writes in it (see ``atomic_folder``).

    Raises:
        ConfigError: naming the output: it is an input, exists without ``overwrite``, lies under a file, or its
            folder cannot be written.
    """
    inputs = [Path(p) for p in inputs if p is not None and p != ""]
    replaceable = [Path(p) for p in replaceable]
    for out in map(Path, outputs):
        found = [(RELATIONS.index(r), r, inp) for inp in inputs if (r := _relation(out, inp, folder))]
        if found:  # the closest relation names the input: one that is the output before one inside it
            _, what, inp = min(found, key=lambda f: f[0])
            raise ConfigError(out, field, f"{what} {inp}; give another destination (inputs are kept)")
        if folder:
            check_folder_destination(out, overwrite, owned)
        elif out.exists() or out.is_symlink():
            if out.is_dir():
                raise ConfigError(out, field, "is a folder; give a file name")
            if not overwrite and not any(same_path(out, r) for r in replaceable):
                raise ConfigError(out, field, "already exists; pass --overwrite to replace it")
        _check_writable(out.parent, out, field)


def _check_writable(folder: Path, out: Path, field: str) -> None:
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(out, field, f"is under {existing}, which is a file, not a folder")
    probe = _temporary_name(existing / out.name)  # a file created and removed at once: the folder takes files
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600))
        probe.unlink()
    except OSError as exc:
        raise ConfigError(out, field, f"its folder {existing} cannot be written: {exc.strerror}") from None
