"""Products computed once per set of inputs and kept on disk: a run does not redo what an earlier
run on the same inputs did (the demand model, all-pairs distance tables).

Each product is a few ``.npy`` arrays named by a key: the sha256 of everything it was computed
from (the arrays and settings it is a function of, and the source of the code that computes it),
so a changed input or a changed function is a different key, never a stale hit. The folder is
``build/cache/`` (or ``$RIDEPOOL_CACHE_DIR``; ``off`` keeps nothing); it may be deleted at any
time, and keeps the last ``KEEP_PER_KIND`` entries of each kind. Writes are atomic (a temporary
file renamed), so two runs filling the same entry at once leave one complete copy; a cache that
cannot be written is skipped with a warning.
"""

from __future__ import annotations

import hashlib
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

CACHE_DIR_ENV = "RIDEPOOL_CACHE_DIR"
KEEP_PER_KIND = 6  #: entries of one kind kept (the oldest go first)
DEFAULT_CACHE_DIR = Path(__file__).resolve().parent.parent / "build" / "cache"


def cache_dir() -> Path | None:
    """Where products are kept; None when ``$RIDEPOOL_CACHE_DIR`` is ``off``."""
    env = os.environ.get(CACHE_DIR_ENV, "")
    if env.lower() == "off":
        return None
    return Path(env) if env else DEFAULT_CACHE_DIR


def key(*parts) -> str:
    """sha256 of ``parts``: arrays (dtype, shape and bytes), strings, numbers, paths of source
    files (their contents) and nested tuples of these."""
    h = hashlib.sha256()

    def feed(part) -> None:
        if isinstance(part, np.ndarray):
            a = np.ascontiguousarray(part)
            if a.dtype == object:
                a = a.astype(str)
            h.update(f"array {a.dtype.str} {a.shape}".encode())
            h.update(a.tobytes())
        elif isinstance(part, Path):
            h.update(b"file ")
            h.update(part.read_bytes())
        elif isinstance(part, tuple | list):
            h.update(f"seq {len(part)}".encode())
            for p in part:
                feed(p)
        else:
            h.update(f"{type(part).__name__} {part!r}".encode())
        h.update(b"\0")

    for p in parts:
        feed(p)
    return h.hexdigest()[:32]


def _paths(kind: str, entry: str, names: tuple[str, ...]) -> list[Path] | None:
    folder = cache_dir()
    if folder is None:
        return None
    return [folder / f"{kind}-{entry}.{name}.npy" for name in names]


def load(kind: str, entry: str, names: tuple[str, ...], mmap: bool = False
         ) -> dict[str, np.ndarray] | None:
    """The arrays ``names`` of entry ``entry`` (read-only), or None if it is not (all) there.
    ``mmap``: mapped, not read: runs on one machine share the pages."""
    paths = _paths(kind, entry, names)
    if paths is None or not all(p.is_file() for p in paths):
        return None
    try:
        arrays = {n: np.load(p, mmap_mode="r" if mmap else None, allow_pickle=False)
                  for n, p in zip(names, paths, strict=True)}
    except Exception as exc:  # empty or truncated (a full disk, a crash): compute it again
        log.warning("cache entry %s-%s unreadable (%s); computing it again", kind, entry, exc)
        return None
    for a in arrays.values():
        if isinstance(a, np.ndarray) and a.flags.writeable:
            a.flags.writeable = False
    return arrays


def save(kind: str, entry: str, arrays: dict[str, np.ndarray]) -> None:
    """Keep ``arrays`` as entry ``entry`` (each file written to a temporary name, then renamed)."""
    paths = _paths(kind, entry, tuple(arrays))
    if paths is None:
        return
    try:
        paths[0].parent.mkdir(parents=True, exist_ok=True)
        for a, path in zip(arrays.values(), paths, strict=True):
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
            try:
                with os.fdopen(fd, "wb") as fh:
                    np.save(fh, np.asarray(a), allow_pickle=False)
                    fh.flush()
                    os.fsync(fh.fileno())  # whole on disk before it takes the name
                os.replace(tmp, path)
            finally:
                if os.path.exists(tmp):
                    os.unlink(tmp)
    except OSError as exc:
        log.warning("could not keep %s-%s in %s (%s); it is computed again next time",
                    kind, entry, paths[0].parent, exc)
        return
    _prune(paths[0].parent, kind)


def _prune(folder: Path, kind: str) -> None:
    """Keep the ``KEEP_PER_KIND`` entries of ``kind`` written last (an edited function or input
    leaves its old entries behind; a run that maps one keeps its pages until it ends)."""
    entries: dict[str, list[Path]] = {}
    for path in folder.glob(f"{kind}-*.npy"):
        entries.setdefault(path.name[len(kind) + 1:].split(".")[0], []).append(path)
    if len(entries) <= KEEP_PER_KIND:
        return

    def written(files: list[Path]) -> float:
        try:
            return max(f.stat().st_mtime for f in files)
        except OSError:
            return 0.0

    for files in sorted(entries.values(), key=written)[:len(entries) - KEEP_PER_KIND]:
        for f in files:
            f.unlink(missing_ok=True)
