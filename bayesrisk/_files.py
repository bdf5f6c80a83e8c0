"""Atomic, no-clobber file writes shared by every writer in the package (no torch import).

One implementation for models, checkpoints, maps, PFM/PNG files and reports:

* the data goes to ``.<name>.tmp-<pid>`` in the destination folder, is flushed and fsynced,
  then renamed onto the target, so an interrupted write never leaves a half-written file;
* without ``overwrite`` an existing target raises :class:`FileExistsError` (``target_path`` set),
  and the final step is a hard link, which fails rather than replace a file created meanwhile;
* a symlink is written through: its target file is replaced and the link is kept;
* a target that exists but is not a regular file (a directory, a device such as /dev/full,
  a FIFO, a socket) is refused, with or without ``overwrite``;
* new files get the usual ``0666 & ~umask`` mode (0644 with the common umask 022); a replaced
  file keeps its mode;
* temporaries left by a process that was killed (``.<name>.tmp-<pid>`` whose pid is no longer
  running) are removed before writing, so a rerun after SIGKILL starts clean.
"""
from __future__ import annotations

import os
import stat
from pathlib import Path

__all__ = ["atomic_write_bytes", "check_writable_target", "remove_stale_temporaries", "pid_alive"]


def pid_alive(pid: int) -> bool:
    """Whether a process with this id is running (on this machine)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def remove_stale_temporaries(path) -> list[Path]:
    """Remove ``.<name>.tmp-<pid>`` files of ``path`` left by processes that no longer run."""
    path = Path(path)
    removed = []
    try:
        candidates = list(path.parent.glob(f".{path.name}.tmp-*"))
    except OSError:
        return removed
    for tmp in candidates:
        pid = tmp.name.rsplit("-", 1)[-1]
        if pid.isdigit() and int(pid) != os.getpid() and not pid_alive(int(pid)) and tmp.is_file():
            try:
                tmp.unlink()
                removed.append(tmp)
            except OSError:
                pass
    return removed


def check_writable_target(path, *, overwrite: bool, hint: str = "pass overwrite=True to replace it") -> Path:
    """Resolve symlinks and refuse targets that must not be written.

    Returns the real path to write. Raises IsADirectoryError for a directory, ValueError for
    a special file (device, FIFO, socket), FileExistsError (with ``filename``) for an existing
    file when ``overwrite`` is False.
    """
    path = Path(path)
    real = Path(os.path.realpath(path)) if path.is_symlink() else path
    try:
        st = os.stat(real)
    except FileNotFoundError:
        return real
    if stat.S_ISDIR(st.st_mode):
        raise IsADirectoryError(f"{path} is a directory, expected a file path")
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{path} exists and is not a regular file (a device, FIFO or socket); "
                         "refusing to write to it: choose a file path")
    if not overwrite:
        raise _exists(path, f"{path} already exists; {hint}")
    return real


def atomic_write_bytes(data: bytes, path, *, overwrite: bool = False, make_parents: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file + fsync + rename); see the module doc.

    Returns ``path`` as given (a symlink stays a symlink; its target holds the new data).
    """
    path = Path(path)
    real = check_writable_target(path, overwrite=overwrite)
    if make_parents:
        real.parent.mkdir(parents=True, exist_ok=True)
    elif not real.parent.is_dir():
        raise FileNotFoundError(f"{real.parent}: destination folder does not exist")
    remove_stale_temporaries(real)
    tmp = real.with_name(f".{real.name}.tmp-{os.getpid()}")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if real.exists():
            os.chmod(tmp, stat.S_IMODE(os.stat(real).st_mode))
        if overwrite:
            os.replace(tmp, real)
        else:
            _link_no_clobber(tmp, real)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def _link_no_clobber(tmp: Path, target: Path) -> None:
    """Move ``tmp`` to ``target`` unless ``target`` appeared meanwhile (hard link, then unlink)."""
    try:
        os.link(tmp, target)
    except FileExistsError:
        raise _exists(target, f"{target} already exists (created while writing); "
                      "pass overwrite=True to replace it") from None
    except OSError:  # no hard links on this file system: plain rename
        os.replace(tmp, target)
        return
    tmp.unlink()


def _exists(path, message: str) -> FileExistsError:
    """FileExistsError with ``target_path`` set (the CLI rewrites the advice as ``--overwrite``)."""
    exc = FileExistsError(message)
    exc.target_path = str(path)
    return exc
