"""The Shenzhen data directory: where it is, and checking its files against PROVENANCE.md.

The directory defaults to ``../shared/data/shenzhen`` relative to the project root and can be
moved with the ``SHENZHEN_DATA_DIR`` environment variable or a ``--data-dir`` option.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

PROJECT_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_DATA_DIR = PROJECT_ROOT.parent / "shared" / "data" / "shenzhen"
DATA_DIR_ENV = "SHENZHEN_DATA_DIR"
PROVENANCE = "PROVENANCE.md"


class DataError(ValueError):
    """A data file is missing, corrupt or malformed."""


@dataclass(frozen=True)
class ProvenanceEntry:
    """One row of PROVENANCE.md: a file name, its sha256 and where it can be had."""

    name: str
    sha256: str
    origin: str


def data_dir(override: str | os.PathLike[str] | None = None) -> Path:
    """The data directory: ``override``, else ``$SHENZHEN_DATA_DIR``, else the default."""
    if override:
        return Path(override)
    env = os.environ.get(DATA_DIR_ENV)
    return Path(env) if env else DEFAULT_DATA_DIR


def read_provenance(directory: Path) -> dict[str, ProvenanceEntry]:
    """Parse the Markdown table of PROVENANCE.md into entries keyed by file name."""
    path = directory / PROVENANCE
    if not path.is_file():
        raise DataError(
            f"{PROVENANCE} not found in the data directory {directory} (set {DATA_DIR_ENV} "
            "or --data-dir to the folder that holds the Shenzhen data)"
        )
    row = re.compile(r"^\|\s*([^|\s]+)\s*\|\s*([0-9a-f]{64})\s*\|\s*(.*?)\s*\|\s*$")
    entries = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        m = row.match(line)
        if m:
            entries[m.group(1)] = ProvenanceEntry(m.group(1), m.group(2), m.group(3))
    return entries


def sha256_of(path: Path) -> str:
    """Hex sha256 of a file, read in chunks."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verified_file(name: str, directory: Path | None = None) -> Path:
    """Path of data file ``name`` after checking it exists and matches its PROVENANCE sha256."""
    directory = data_dir() if directory is None else Path(directory)
    entries = read_provenance(directory)
    entry = entries.get(name)
    path = directory / name
    if not path.is_file():
        where = entry.origin if entry else "see PROVENANCE.md for the public sources"
        raise DataError(f"data file {name} not found: looked for {path}; it can be had from: {where}")
    if entry is None:
        raise DataError(f"data file {name} has no sha256 in {directory / PROVENANCE}")
    actual = sha256_of(path)
    if actual != entry.sha256:
        raise DataError(
            f"checksum mismatch for {path}: sha256 {actual}, expected {entry.sha256} "
            f"(from {PROVENANCE}); the file is corrupt or a different version"
        )
    return path


def load_mat_array(path: Path, n_columns: int) -> np.ndarray:
    """The single numeric array stored in a MATLAB file, checked for shape and numeric type."""
    import scipy.io

    try:
        content = scipy.io.loadmat(str(path))
    except Exception as exc:  # scipy raises several types for unreadable files
        raise DataError(f"{path} is not a readable MATLAB file: {exc}") from exc
    arrays = {k: v for k, v in content.items() if not k.startswith("__")}
    if len(arrays) != 1:
        raise DataError(f"{path}: expected one array, found {sorted(arrays)}")
    (key, arr), = arrays.items()
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "fiu":
        kind = getattr(arr, "dtype", type(arr))
        raise DataError(f"{path}: array {key!r} must be numeric, found {kind}")
    if arr.ndim != 2 or arr.shape[1] != n_columns:
        raise DataError(f"{path}: array {key!r} must have {n_columns} columns, has shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise DataError(f"{path}: array {key!r} has a non-numeric cell at row {bad[0] + 1}, "
                        f"column {bad[1] + 1}")
    return arr.astype(float)
