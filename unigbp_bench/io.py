"""Crash-safe outputs: every file is written to a temporary name beside it, then renamed.

Rules every writer here follows (the README's "Outputs" paragraph says the same):

* Only regular files are written. An existing target that is not a regular file (a folder, a device
  node such as ``/dev/null``, a FIFO, a socket) is refused with :class:`OutputError`; it is never
  replaced.
* A symbolic link is written *through*: the file it points to is replaced (atomically, beside the
  link's target) and the link stays. A link to something that is not a regular file is refused like
  that thing itself.
* Permissions: a new file gets ``0o666 & ~umask`` (0644 with the usual umask 022); a replaced file
  keeps its mode.
* A write that fails (disk full, quota, I/O error) removes its temporary file and raises
  :class:`OutputError`: the target is either the complete new file or untouched, never partial.
"""

from __future__ import annotations

import io
import os
import stat
import tempfile
from pathlib import Path

import numpy as np


class OutputError(OSError):
    """An output cannot be written (the message names the path and what to do)."""


def printable(text: str) -> str:
    """``text`` with every character a terminal could act on escaped (one line, no control codes).

    Newlines, carriage returns, ESC (terminal escape sequences), DEL and the other C0/C1 control
    characters become Python-style escapes (``\\n``, ``\\x1b``); everything else is kept.
    """
    out = []
    for ch in str(text):
        code = ord(ch)
        if code < 0x20 or 0x7F <= code < 0xA0:
            out.append({"\n": "\\n", "\r": "\\r", "\t": "\\t"}.get(ch, f"\\x{code:02x}"))
        else:
            out.append(ch)
    return "".join(out)


class InputError(OSError):
    """A file cannot be read as input (``str``: the reason). ``kind``: ``"folder"``, ``"special"`` (a
    device, FIFO or socket) or ``"large"`` (over the cap)."""

    def __init__(self, message: str, kind: str):
        super().__init__(message)
        self.kind = kind


def read_regular(path, limit: int) -> bytes:
    """The bytes of a regular file, read without blocking and never more than ``limit`` bytes.

    A folder, a device (``/dev/zero``), a FIFO or a socket is refused before it is opened for reading,
    and the open is non-blocking, so a FIFO that appears in between cannot hang the reader either.

    Raises
    ------
    FileNotFoundError
        No such file.
    InputError
        Not a regular file (the message says what it is), or larger than ``limit``.
    OSError
        Any other refusal of the system (permissions, I/O error).
    """
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"is {_kind(st.st_mode)}, not a regular file", _input_kind(st.st_mode))
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):  # replaced between the stat and the open
            raise InputError(f"is {_kind(mode)}, not a regular file", _input_kind(mode))
        chunks, size = [], 0
        while size <= limit:
            chunk = os.read(fd, limit + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    finally:
        os.close(fd)
    if size > limit:
        raise InputError(f"larger than {limit} bytes, the most read", "large")
    return b"".join(chunks)


def _input_kind(mode: int) -> str:
    return "folder" if stat.S_ISDIR(mode) else "special"


def _umask() -> int:
    """The process umask (read without changing it where /proc allows, else by setting it back)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def check_output_file(path) -> Path:
    """The real path a file output will be written to, checked before any work.

    Follows symbolic links (they are written through); refuses a target that exists and is not a
    regular file.

    Parameters
    ----------
    path : str or Path
        The output file as the user gave it.

    Returns
    -------
    Path
        The path that will be replaced (the link's target for a symbolic link).

    Raises
    ------
    OutputError
        When the target is a folder, a device, a FIFO or a socket.
    """
    given = Path(path)
    real = Path(os.path.realpath(given))
    try:
        st = os.stat(real)
    except (FileNotFoundError, NotADirectoryError):  # a new file (a missing folder is reported on mkdir)
        return real
    except OSError as e:
        raise OutputError(f"cannot write {printable(given)}: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        what = _kind(st.st_mode)
        via = f" (a link to {printable(real)})" if real != Path(os.path.abspath(given)) else ""
        hint = "; give a file name inside it" if stat.S_ISDIR(st.st_mode) else "; only regular files are written"
        raise OutputError(f"{printable(given)}{via} is {what}, not a regular file{hint}")
    return real


def _prepare(path) -> tuple[Path, Path]:
    given = Path(path)
    real = check_output_file(given)
    try:
        real.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"cannot create folder {printable(real.parent)}: {e.strerror}") from None
    return given, real


def ensure_writable(folder) -> Path:
    """Create ``folder`` if needed and check a file can be written there, before any long work."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise OutputError(f"cannot write in {printable(folder)}: {e.strerror}; choose another --out") from None
    return folder


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder + rename).

    See the module docstring for the rules (regular files only, links written through, umask
    respected, nothing partial on failure).

    Returns
    -------
    Path
        ``path`` as given.

    Raises
    ------
    OutputError
        The target is not a regular file, or the write failed (the message names the path and the
        reason, e.g. "No space left on device"); no temporary file is left behind.
    """
    given, real = _prepare(path)
    try:
        mode = stat.S_IMODE(os.stat(real).st_mode)
    except FileNotFoundError:
        mode = 0o666 & ~_umask()
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{real.name}.", suffix=".tmp", dir=real.parent)
    except OSError as e:
        raise OutputError(f"cannot write in {printable(real.parent)}: {e.strerror}") from None
    try:
        with os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), mode)
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, real)
    except OSError as e:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"cannot write {printable(given)}: {e.strerror or e} (nothing was written)") from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return given


def atomic_write_text(path, text: str) -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_savez(path, **arrays) -> Path:
    """``numpy.savez_compressed`` through :func:`atomic_write_bytes`."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_savefig(fig, path, **kwargs) -> Path:
    """Save a matplotlib figure atomically (format from the suffix)."""
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", **kwargs)
    return atomic_write_bytes(path, buf.getvalue())
