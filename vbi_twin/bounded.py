"""The project's one reader of input files: size limit checked before reading, regular files only.

Every file the tool reads as input (scenario YAML, road CSV, imported modes, ROS params files, sweep
vehicle files, sweep parts and tables, summaries) goes through :func:`checked_file`, :func:`read_bytes`
or :func:`read_text`:

- the path must name a regular file: a device (``/dev/zero``), a named pipe, a socket or a folder is
  refused before it is opened (``os.stat`` does not block on a pipe);
- its size must be at most the limit of its kind (:data:`LIMITS`), checked from ``stat`` before
  reading, and again while reading (at most ``limit + 1`` bytes are read, so a file that grows after
  the check cannot be read past its limit);
- every refusal is a :class:`~vbi_twin.errors.FieldError` naming the field, the path and the limit.

Rosbag2 storage files are not read through here: they are read record by record (bags.md), and their
reader refuses records past its own limits.
"""

from __future__ import annotations

import os
import stat
import zipfile
from pathlib import Path

from .errors import FieldError

__all__ = ['LIMITS', 'checked_file', 'checked_npz', 'format_bytes', 'read_bytes', 'read_text']

MiB = 2 ** 20

# Largest input file of each kind, bytes. A scenario with 100,000 sensors is about 4 MB; a road profile
# at 1 mm spacing over 1 km with 4 tracks is about 50 MB; 200 modes on a 3 × 10,000-node deck grid are
# 48 MB as .npz and about 130 MB as text.
LIMITS: dict[str, int] = {
    'scenario': 64 * MiB,
    'road': 128 * MiB,
    'modes': 512 * MiB,
    'params': 16 * MiB,
    'vehicles': 16 * MiB,
    'traffic': 64 * MiB,
    'sweep_part': 256 * MiB,
    'sweep_table': 1024 * MiB,
    'summary': 64 * MiB,
    'bag metadata': 16 * MiB,
}


def format_bytes(n: int) -> str:
    """``n`` bytes as a short text (``'64 MiB'``, ``'1.5 GiB'``, ``'812 bytes'``)."""
    if n < 10 * 1024:
        return f'{n} bytes'
    if n < 2 ** 30:
        return f'{n / MiB:.3g} MiB'
    return f'{n / 2 ** 30:.3g} GiB'


def _limit(kind: str, limit: int | None) -> int:
    return LIMITS[kind] if limit is None else int(limit)


def checked_file(path: str | os.PathLike[str], field: str, kind: str, limit: int | None = None) -> Path:
    """``path`` if it names an existing regular file of at most the limit for ``kind`` (bytes; ``limit``
    overrides :data:`LIMITS`), else a FieldError on ``field``. Symbolic links are followed."""
    path = Path(path)
    limit = _limit(kind, limit)
    try:
        info = os.stat(path)
    except FileNotFoundError:
        raise FieldError(field, f'no such file: {path}') from None
    except OSError as exc:
        raise FieldError(field, f'cannot read {path}: {exc.strerror}') from None
    if not stat.S_ISREG(info.st_mode):
        what = ('a folder' if stat.S_ISDIR(info.st_mode) else 'a named pipe' if stat.S_ISFIFO(info.st_mode)
                else 'a device' if stat.S_ISCHR(info.st_mode) or stat.S_ISBLK(info.st_mode) else 'not a file')
        raise FieldError(field, f'{path} is {what}, not a regular file; give a {kind} file')
    if info.st_size > limit:
        raise FieldError(field, f'{path} is {format_bytes(info.st_size)}, larger than the {format_bytes(limit)} '
                                f'limit for a {kind} file')
    return path


def read_bytes(path: str | os.PathLike[str], field: str, kind: str, limit: int | None = None) -> bytes:
    """The bytes of a regular file of at most the limit (see :func:`checked_file`)."""
    path = checked_file(path, field, kind, limit)
    limit = _limit(kind, limit)
    try:
        with open(path, 'rb') as handle:
            data = handle.read(limit + 1)
    except OSError as exc:
        raise FieldError(field, f'cannot read {path}: {exc.strerror}') from None
    if len(data) > limit:
        raise FieldError(field, f'{path} grew past the {format_bytes(limit)} limit for a {kind} file while '
                                'it was read')
    return data


def read_text(path: str | os.PathLike[str], field: str, kind: str, limit: int | None = None) -> str:
    """The UTF-8 text of a regular file of at most the limit (see :func:`checked_file`)."""
    data = read_bytes(path, field, kind, limit)
    try:
        return data.decode('utf-8')
    except UnicodeDecodeError as exc:
        raise FieldError(field, f'{Path(path)} is not UTF-8 text (byte {exc.start})') from None


def checked_npz(path: str | os.PathLike[str], field: str, kind: str, limit: int | None = None) -> Path:
    """``path`` checked as :func:`checked_file`, and as a zip whose members expand to at most the limit
    (so a small compressed archive cannot unpack to gigabytes)."""
    path = checked_file(path, field, kind, limit)
    limit = _limit(kind, limit)
    try:
        with zipfile.ZipFile(path) as archive:
            expanded = sum(member.file_size for member in archive.infolist())
    except (zipfile.BadZipFile, OSError):
        return path         # not a zip: the caller's own check says so
    if expanded > limit:
        raise FieldError(field, f'{path} expands to {format_bytes(expanded)}, larger than the '
                                f'{format_bytes(limit)} limit for a {kind} file')
    return path
