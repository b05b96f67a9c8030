"""Locate SUMO's executables inside the ``eclipse-sumo`` wheel (no system SUMO, no SUMO_HOME)."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path


class SumoNotFoundError(RuntimeError):
    """The ``eclipse-sumo`` wheel (or one of its executables) is not installed."""


def sumo_home() -> Path:
    """The SUMO installation that ships inside the ``eclipse-sumo`` wheel.

    Found from the package's location without importing it: importing ``sumo`` rewrites
    PROJ_LIB/PROJ_DATA, which would point pyproj at SUMO's copy of the PROJ database.
    """
    spec = importlib.util.find_spec("sumo")
    if spec is None or spec.origin is None:
        raise SumoNotFoundError(
            "the 'eclipse-sumo' package is not installed; run `make test` or "
            "`pip install -e .` to install the project's dependencies"
        )
    return Path(spec.origin).parent


def sumo_binary(name: str) -> str:
    """Absolute path of a SUMO executable (``sumo``, ``netconvert``, ``duarouter``, ...)."""
    path = sumo_home() / "bin" / name
    if not path.exists():
        raise SumoNotFoundError(f"SUMO executable {name!r} not found at {path}")
    return str(path)


def sumo_env() -> dict[str, str]:
    """Environment for SUMO subprocesses: SUMO_HOME and the PROJ database of the wheel, as
    the wheel's own launchers set them (without PROJ_DATA SUMO prints "Cannot find proj.db")."""
    env = dict(os.environ)
    home = sumo_home()
    env["SUMO_HOME"] = str(home)
    if not env.get("PROJ_LIB") and not env.get("PROJ_DATA"):
        env["PROJ_LIB"] = env["PROJ_DATA"] = str(home / "data" / "proj")
    return env



def die_with_parent():
    """A ``preexec_fn`` that makes a child process get SIGTERM when its parent dies (Linux
    ``PR_SET_PDEATHSIG``), so netconvert or duarouter never outlives the run that started it.

    libc is loaded here, in the parent: the child, between fork and exec, only calls ``prctl``.
    None where there is no ``prctl``."""
    import ctypes
    import signal

    try:
        prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    sigterm = int(signal.SIGTERM)

    def preexec() -> None:
        prctl(1, sigterm)  # PR_SET_PDEATHSIG

    return preexec


#: what SUMO's tools print when the disk refuses a write, and the errno it stands for
_DISK_MESSAGES = (("File too large", "EFBIG"), ("No space left on device", "ENOSPC"),
                  ("Disk quota exceeded", "EDQUOT"), ("Read-only file system", "EROFS"))


def tool_failure(tool: str, returncode: int, stderr: str, output: Path | str) -> Exception:
    """The error for a SUMO tool (netconvert, duarouter, sumo) that exited with
    ``returncode``, writing ``output``: an :class:`OSError` with the errno when the disk
    refused its writes (a file-size limit kills it with SIGXFSZ and no message; a full disk
    or a read-only one it reports), which the command lines explain in one line; else a
    RuntimeError with the end of its stderr."""
    import errno
    import signal

    if returncode == -signal.SIGXFSZ:
        return OSError(errno.EFBIG, f"File too large ({tool} was stopped by the file-size limit, "
                                    "ulimit -f)", str(output))
    for text, name in _DISK_MESSAGES:
        if text in stderr:
            return OSError(getattr(errno, name), f"{text} ({tool})", str(output))
    if returncode < 0:
        try:
            how = f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            how = f"killed by signal {-returncode}"
        return RuntimeError(f"{tool} {how} while writing {output}: {stderr.strip()[-2000:]}")
    return RuntimeError(f"{tool} failed ({returncode}) writing {output}:\n{stderr[-4000:]}")

