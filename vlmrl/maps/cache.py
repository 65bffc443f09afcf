"""On-disk cache of compiled lane graphs, keyed by the OpenDRIVE file's content hash and the format version."""

from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np

# Bump whenever the compiled arrays change meaning or layout, so stale caches are never read.
FORMAT_VERSION = 5


def cache_dir() -> Path:
    """$VLMRL_CACHE_DIR if set, else ~/.cache/vlmrl/maps."""
    override = os.environ.get("VLMRL_CACHE_DIR")
    return Path(override).expanduser() if override else Path.home() / ".cache" / "vlmrl" / "maps"


def cache_key(data: bytes) -> str:
    """Hash of the map bytes and FORMAT_VERSION: a changed file or a new graph layout misses the cache."""
    return hashlib.sha256(f"vlmrl-lanegraph-v{FORMAT_VERSION}\n".encode() + data).hexdigest()


def cache_path(data: bytes, directory: Path | None = None) -> Path:
    """Where the compiled graph of these map bytes is cached, in `directory` or `cache_dir()`."""
    return (directory or cache_dir()) / f"{cache_key(data)}.npz"


def read_cached(path: Path) -> dict[str, np.ndarray] | None:
    """The cached arrays, or None when absent or unreadable (a damaged file is simply recompiled)."""
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {name: archive[name] for name in archive.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        return None


def write_cached(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Write atomically (temp file + rename) so concurrent readers never see a partial file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            np.savez(handle, allow_pickle=False, **arrays)  # as read_cached reads them
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
