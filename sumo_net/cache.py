"""Products computed once per set of inputs and kept on disk: a run does not redo what an earlier
run on the same inputs did (the demand model, all-pairs distance tables).

Each product is a few ``.npy`` arrays named by a key: the sha256 of everything it was computed
from (the arrays and settings it is a function of, and the source of the code that computes it),
so a changed input or a changed function is a different key, never a stale hit. The folder is
``build/cache/`` (or ``$RIDEPOOL_CACHE_DIR``; ``off`` keeps nothing); it may be deleted at any
time, and keeps the last ``KEEP_PER_KIND`` entries of each kind. Writes are atomic (a temporary
file renamed), so two runs filling the same entry at once leave one complete copy; a cache that
cannot be written (read-only, full, a file-size limit) is skipped with a warning.

An entry is used only if every array matches the sha256 of its payload (dtype, shape and bytes)
that ``{kind}-{entry}.sha256.json`` records; that manifest is written last, after the arrays, so
an entry without one is incomplete. A damaged entry (a flipped byte in a header or a body, a
truncated or missing file, a manifest that does not parse) is logged, deleted and computed again.
"""

from __future__ import annotations

import hashlib
import json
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


MANIFEST = "sha256.json"  #: the name part of an entry's manifest: ``{kind}-{entry}.sha256.json``


def _paths(kind: str, entry: str, names: tuple[str, ...]) -> list[Path] | None:
    folder = cache_dir()
    if folder is None:
        return None
    return [folder / f"{kind}-{entry}.{name}.npy" for name in names]


def _manifest(kind: str, entry: str) -> Path:
    folder = cache_dir()
    assert folder is not None
    return folder / f"{kind}-{entry}.{MANIFEST}"


def payload_hash(a: np.ndarray) -> str:
    """sha256 of an array's payload: dtype, shape and bytes (C order)."""
    h = hashlib.sha256(f"{a.dtype.str} {a.shape}".encode())
    c = np.ascontiguousarray(a)
    h.update(c.data.cast("B") if c.size else b"")
    return h.hexdigest()


def load(kind: str, entry: str, names: tuple[str, ...], mmap: bool = False
         ) -> dict[str, np.ndarray] | None:
    """The arrays ``names`` of entry ``entry`` (read-only), or None if it is not (all) there or
    does not match its manifest (then it is deleted, to be computed again). ``mmap``: mapped,
    not read: runs on one machine share the pages (the hash is taken of the mapped pages, so
    what was checked is what is used)."""
    paths = _paths(kind, entry, names)
    if paths is None:
        return None
    manifest = _manifest(kind, entry)
    if not manifest.is_file():  # never written whole, or written by code before manifests
        return None
    try:
        recorded = json.loads(manifest.read_text(encoding="utf-8"))
        if not isinstance(recorded, dict) or recorded.get("entry") != f"{kind}-{entry}":
            raise ValueError("its manifest names another entry")
        hashes = recorded.get("sha256")
        if not isinstance(hashes, dict) or set(names) - set(hashes):
            raise ValueError(f"its manifest lacks {', '.join(sorted(set(names) - set(hashes or {})))}")
        arrays = {}
        for n, p in zip(names, paths, strict=True):
            a = np.load(p, mmap_mode="r" if mmap else None, allow_pickle=False)
            if not isinstance(a, np.ndarray) or payload_hash(a) != hashes[n]:
                raise ValueError(f"{p.name} does not match the sha256 of its manifest")
            arrays[n] = a
    except Exception as exc:  # damaged, truncated or missing (a full disk, a crash, bit rot)
        log.warning("cache entry %s-%s is damaged (%s); deleted, computing it again", kind,
                    entry, " ".join(str(exc).split()))
        _delete(kind, entry, paths)
        return None
    for a in arrays.values():
        if a.flags.writeable:
            a.flags.writeable = False
    return arrays


def _delete(kind: str, entry: str, paths: list[Path]) -> None:
    """Remove an entry's files (manifest first: a reader never pairs it with new arrays)."""
    for f in (_manifest(kind, entry), *paths):
        try:
            f.unlink(missing_ok=True)
        except OSError:
            pass  # a read-only cache: the entry stays damaged and is computed every time


def _write_atomic(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())  # whole on disk before it takes the name
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def save(kind: str, entry: str, arrays: dict[str, np.ndarray]) -> None:
    """Keep ``arrays`` as entry ``entry`` (each file written to a temporary name, then renamed;
    the manifest of their hashes last)."""
    paths = _paths(kind, entry, tuple(arrays))
    if paths is None:
        return
    hashes = {}
    try:
        paths[0].parent.mkdir(parents=True, exist_ok=True)
        for (name, a), path in zip(arrays.items(), paths, strict=True):
            a = np.asarray(a)
            hashes[name] = payload_hash(a)
            _write_atomic(path, lambda fh, a=a: np.save(fh, a, allow_pickle=False))
        text = json.dumps({"entry": f"{kind}-{entry}", "sha256": hashes}, indent=1)
        _write_atomic(_manifest(kind, entry), lambda fh: fh.write(text.encode()))
    except OSError as exc:
        log.warning("could not keep %s-%s in %s (%s); it is computed again next time",
                    kind, entry, paths[0].parent, exc)
        return
    _prune(paths[0].parent, kind)


def _prune(folder: Path, kind: str) -> None:
    """Keep the ``KEEP_PER_KIND`` entries of ``kind`` written last (an edited function or input
    leaves its old entries behind; a run that maps one keeps its pages until it ends)."""
    entries: dict[str, list[Path]] = {}
    for path in folder.glob(f"{kind}-*"):  # arrays and manifests (not the ".tmp" files)
        entries.setdefault(path.name[len(kind) + 1:].split(".")[0], []).append(path)
    if len(entries) <= KEEP_PER_KIND:
        return

    def written(files: list[Path]) -> float:
        try:
            return max(f.stat().st_mtime for f in files)
        except OSError:
            return 0.0

    for files in sorted(entries.values(), key=written)[:len(entries) - KEEP_PER_KIND]:
        for f in sorted(files, key=lambda f: not f.name.endswith(MANIFEST)):  # manifest first
            try:
                f.unlink(missing_ok=True)
            except OSError:
                return
