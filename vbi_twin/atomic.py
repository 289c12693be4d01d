"""The project's one atomic-write helper: a file is either complete and in place, or absent.

Every writer of the project (scenarios, summaries, tables, plots, bags, sweep parts) goes through
:func:`atomic_write` or :func:`atomic_directory`; an append-only log (the live twin's ``events.jsonl``)
through :func:`append_line`. The result gets the usual permissions: 0666 (files) or
0777 (directories) less the process umask, like any file a program creates with ``open``.

Only a new path or a regular file is written (a directory, for :func:`atomic_directory`): a target that is
a named pipe, a device, a socket or a directory is refused before anything is written
(:class:`vbi_twin.errors.FieldError` naming the path, exit 2), since a rename would replace it.
"""

from __future__ import annotations

import os
import shutil
import stat
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from vbi_twin.errors import FieldError

__all__ = ['append_line', 'atomic_directory', 'atomic_write', 'atomic_write_bytes', 'atomic_write_text', 'check_target',
           'current_umask']

_KINDS = ((stat.S_ISDIR, 'a directory'), (stat.S_ISFIFO, 'a named pipe'), (stat.S_ISCHR, 'a character device'),
          (stat.S_ISBLK, 'a block device'), (stat.S_ISSOCK, 'a socket'))


def current_umask() -> int:
    """The process umask (read without changing it for longer than the call)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_target(path: str | os.PathLike[str], directory: bool = False) -> Path:
    """``path`` if it is new or a regular file (a directory when ``directory``); else FieldError naming it.

    The target is looked at through symbolic links (a link to a pipe is a pipe)."""
    path = Path(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        return path
    except OSError as exc:
        raise FieldError(str(path), f'cannot be written: {exc.strerror or exc}') from None
    if (stat.S_ISDIR if directory else stat.S_ISREG)(mode):
        return path
    kind = 'a regular file' if stat.S_ISREG(mode) else next(
        (name for test, name in _KINDS if test(mode)), 'not a regular file')
    wanted = 'a directory' if directory else 'a regular file'
    raise FieldError(str(path), f'is {kind}; only a new path or {wanted} is written (nothing was written)')


def _make_parent(path: Path) -> None:
    """The folders above ``path`` (FieldError naming ``path`` when one cannot be made, e.g. a file sits there)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FieldError(str(path), f'its folder cannot be made: {exc.strerror or exc}') from None


def atomic_write(path: str | os.PathLike[str], writer: Callable[[BinaryIO], object]) -> Path:
    """Write ``path`` atomically: ``writer(handle)`` fills a temporary file in the same folder, which is
    flushed to disk and renamed over ``path`` (``os.replace``). Parent folders are made. On any
    exception (KeyboardInterrupt included) the temporary file is removed and ``path`` is untouched.
    A target that is not a regular file (a directory, pipe, device) is refused (:func:`check_target`)."""
    path = check_target(path)
    _make_parent(path)
    fd, tmp = tempfile.mkstemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent)
    try:
        with os.fdopen(fd, 'wb') as handle:
            writer(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write(path, lambda handle: handle.write(data))


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (see :func:`atomic_write`)."""
    return atomic_write_bytes(path, text.encode('utf-8'))


@contextmanager
def atomic_directory(path: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Build a directory atomically: yields an empty temporary directory beside ``path``; when the block
    ends without an exception it is renamed to ``path`` (an existing ``path`` is replaced only with
    ``overwrite``, else FileExistsError before anything is written). On an exception it is removed."""
    path = check_target(path, directory=True)
    if path.exists() and not overwrite:
        raise FileExistsError(f'{path}: already exists')
    _make_parent(path)
    tmp = Path(tempfile.mkdtemp(prefix=f'.{path.name}.', suffix='.tmp', dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~current_umask())
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f'.{path.name}.', suffix='.old', dir=path.parent))
            os.replace(path, old / 'previous')
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def append_line(path: str | os.PathLike[str], line: str) -> None:
    """Append one line (a newline added) to the log ``path``: one ``write`` on an ``O_APPEND`` descriptor,
    then ``fsync``, so a line is on disk once this returns and a process killed meanwhile leaves at most its
    own line partial (no newline: :func:`read_lines` drops it; a later append starts on a new line, so the
    partial one stays a line of its own). Parent folders are made."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    data = (line.rstrip('\n') + '\n').encode()
    fd = os.open(target, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o666)
    try:
        size = os.fstat(fd).st_size
        if size and os.pread(fd, 1, size - 1) != b'\n':
            data = b'\n' + data          # after a partial line (a killed writer): this line stays whole
        written = os.write(fd, data)
        while written < len(data):
            written += os.write(fd, data[written:])
        os.fsync(fd)
    finally:
        os.close(fd)


def read_lines(path: str | os.PathLike[str]) -> list[str]:
    """The complete lines of a log written by :func:`append_line` (a last line without newline dropped)."""
    text = Path(path).read_text()
    lines = text.split('\n')
    return [ln for ln in lines[:-1] if ln]
