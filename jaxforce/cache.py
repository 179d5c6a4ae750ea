"""The on-disk caches: where they live, atomic writes, and entries that heal.

Two caches share one folder (``$JAXFORCE_CACHE``, else ``~/.cache/jaxforce``): IK results as
``<key>.npz`` files (``kinematics.reachability``) and XLA's compiled programs under ``xla/``
(the command line only). A cache entry that cannot be read is treated as a miss: it is removed,
reported once as a :class:`CacheWarning` naming the file, and written again by the run.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = [
    "CacheInfo",
    "CacheWarning",
    "cache_info",
    "check_compile_cache",
    "clear_cache",
    "default_cache_dir",
    "read_arrays",
    "write_arrays",
]

_TMP_SUFFIX = ".tmp"  # temporary names end so: never read as entries, swept by clear_cache


class CacheWarning(UserWarning):
    """An unreadable cache entry was removed (it is recomputed and written again)."""


def default_cache_dir() -> Path:
    """``$JAXFORCE_CACHE`` if set, else ``~/.cache/jaxforce`` (read at call time)."""
    env = os.environ.get("JAXFORCE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "jaxforce"


def _discard(path: Path, reason: str) -> None:
    try:
        path.unlink()
    except FileNotFoundError:
        pass  # a concurrent run removed it first
    warnings.warn(f"unreadable cache entry {str(path)!r} ({reason}) removed; it will be rewritten",
                  CacheWarning, stacklevel=3)


def read_arrays(path, fields) -> dict | None:
    """The arrays ``fields`` of the ``.npz`` entry ``path``, or ``None`` on a miss.

    A file that is truncated, zeroed, not an archive or lacks a field is a miss too: it is removed
    and reported once as a :class:`CacheWarning`.
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            return {name: data[name] for name in fields}
    except FileNotFoundError:
        return None
    except Exception as e:  # noqa: BLE001 - any failure to read means the entry is unusable
        _discard(path, f"{type(e).__name__}: {e}")
        return None


def write_arrays(path, arrays: dict) -> Path:
    """Write ``arrays`` as the compressed ``.npz`` entry ``path``, atomically.

    The data go to a unique temporary name in the same folder, then ``os.replace`` renames it:
    a concurrent reader, or a run killed mid-write, never leaves a half-written entry.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=_TMP_SUFFIX)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _compile_entry_is_readable(data: bytes) -> bool:
    from jax._src import compilation_cache  # JAX's own decoder of its cache entries

    try:
        body = compilation_cache.decompress_executable(data)
    except Exception:  # noqa: BLE001 - zeroed or truncated: the decompressor rejects it
        return False
    return len(body) > 8  # an 8-byte compile time, then the executable


def check_compile_cache(folder) -> list[Path]:
    """Remove XLA cache entries (``*-cache`` files) that cannot be decoded; return them.

    JAX skips an entry it cannot read (with a warning on every run) and never writes it again,
    since the file exists. Removed entries are compiled and written by the next run that needs
    them. One :class:`CacheWarning` names the first removed file and the count.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for entry in sorted(folder.glob("*-cache")):
        try:
            data = entry.read_bytes()
        except OSError:
            data = b""
        if not _compile_entry_is_readable(data):
            entry.unlink(missing_ok=True)
            entry.with_name(entry.name[: -len("-cache")] + "-atime").unlink(missing_ok=True)
            removed.append(entry)
    if removed:
        more = f" and {len(removed) - 1} more" if len(removed) > 1 else ""
        warnings.warn(f"unreadable XLA cache entry {str(removed[0])!r}{more} removed; "
                      "it will be compiled and rewritten", CacheWarning, stacklevel=2)
    return removed


class CacheInfo(NamedTuple):
    """What a cache folder holds.

    Attributes:
      folder: the cache folder.
      ik_entries: number of IK result files.
      ik_bytes: their size [bytes].
      xla_entries: number of compiled XLA programs.
      xla_bytes: size of the ``xla/`` folder [bytes].
    """

    folder: Path
    ik_entries: int
    ik_bytes: int
    xla_entries: int
    xla_bytes: int


def cache_info(folder=None) -> CacheInfo:
    """Count the entries of the cache ``folder`` (default :func:`default_cache_dir`)."""
    folder = Path(folder) if folder is not None else default_cache_dir()
    ik = list(folder.glob("*.npz")) if folder.is_dir() else []
    xla_dir = folder / "xla"
    xla = [p for p in xla_dir.rglob("*") if p.is_file()] if xla_dir.is_dir() else []
    n_xla = sum(p.name.endswith("-cache") for p in xla)
    return CacheInfo(folder, len(ik), sum(p.stat().st_size for p in ik), n_xla,
                     sum(p.stat().st_size for p in xla))


def clear_cache(folder=None) -> CacheInfo:
    """Remove every IK entry, temporary file and XLA program of the cache ``folder``; return what
    it held. Other files in the folder are left alone."""
    info = cache_info(folder)
    if info.folder.is_dir():
        for p in list(info.folder.glob("*.npz")) + list(info.folder.glob(f".*{_TMP_SUFFIX}")):
            p.unlink(missing_ok=True)
        shutil.rmtree(info.folder / "xla", ignore_errors=True)
    return info
