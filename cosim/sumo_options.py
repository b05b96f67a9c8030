"""SUMO's command-line options as this SUMO knows them (``sumo --save-template``), and the ones
the co-simulation owns: what ``sumo.extra_args`` may pass through. No libsumo here (the
scenario's validation reads it)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sumo_net.binaries import sumo_binary

#: SUMO options the co-simulation sets itself from the scenario: refused in ``sumo.extra_args``
OWNED_OPTIONS = frozenset({
    "configuration-file", "save-configuration", "save-configuration.relative", "save-template",
    "save-schema", "net-file", "route-files", "additional-files", "seed", "random",
    "step-length", "begin", "end", "device.taxi.dispatch-algorithm",
    "device.taxi.idle-algorithm", "device.taxi.dispatch-period",
    "device.taxi.dispatch-algorithm.params", "tripinfo-output",
    "tripinfo-output.write-unfinished", "fcd-output", "fcd-output.geo", "fcd-output.params",
    "device.fcd.period", "mesosim", "meso-junction-control", "meso-edgelength", "remote-port",
    "num-clients", "start", "quit-on-end", "window-size", "output-prefix"})
#: what the co-simulation sets unless ``sumo.extra_args`` says otherwise
DEFAULT_OPTIONS = {"no-step-log": "true", "no-warnings": "true", "duration-log.disable": "true",
                   "time-to-teleport": "300", "collision.action": "warn"}
#: the list options whose files a user adds (``sumo.route_files``, ``sumo.additional_files``)
FILE_LISTS = ("additional-files", "route-files")


@dataclass(frozen=True)
class SumoOption:
    name: str
    type: str  #: SUMO's type: BOOL, INT, FLOAT, TIME, STR, FILE, STR[], ...
    section: str = ""  #: its section of SUMO's configuration: input, output, report, ...


def sumo_options() -> dict[str, SumoOption]:
    """Every option of this SUMO and its synonyms → the option (from ``sumo --save-template``,
    read once a process)."""
    global _OPTIONS
    if _OPTIONS is None:
        import subprocess
        import tempfile
        import xml.etree.ElementTree as ET

        from sumo_net.binaries import sumo_env

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "template.xml"
            subprocess.run([sumo_binary("sumo"), "--save-template", str(path)], env=sumo_env(),
                           capture_output=True, check=False)
            root = ET.parse(path).getroot()
        options: dict[str, SumoOption] = {}
        for section in root:
            for element in section:
                opt = SumoOption(element.tag, element.get("type", "STR"), section.tag)
                for name in [element.tag, *element.get("synonymes", "").split()]:
                    options[name] = opt
        _OPTIONS = options
    return _OPTIONS


_OPTIONS: dict[str, SumoOption] | None = None
_BOOL_WORDS = ("true", "false", "on", "off", "yes", "no", "1", "0", "x", "-")


def parse_sumo_args(args: list[str]) -> list[tuple[str, str | None]]:
    """``--name value`` / ``--name=value`` / ``-n value`` / a bare boolean ``--name`` → [(SUMO's
    option name, its value or None)]; :class:`ValueError` naming what is wrong (an unknown
    option, a value without an option, a missing value)."""
    options = sumo_options()
    out: list[tuple[str, str | None]] = []
    i = 0
    while i < len(args):
        token = args[i]
        if not token.startswith("-") or token in ("-", "--"):
            raise ValueError(f"options and their values ({token!r} is no option: SUMO options "
                             "start with '-' or '--')")
        name, eq, value = token.lstrip("-").partition("=")
        opt = options.get(name)
        if opt is None:
            raise ValueError(f"options SUMO knows (it has no option {token!r}; sumo --help "
                             "lists them)")
        if eq:
            out.append((opt.name, value))
        elif opt.type == "BOOL":
            nxt = args[i + 1] if i + 1 < len(args) else ""
            if nxt.lower() in _BOOL_WORDS:
                out.append((opt.name, nxt))
                i += 1
            else:
                out.append((opt.name, None))
        else:
            if i + 1 >= len(args):
                raise ValueError(f"a value after {token!r} ({opt.type})")
            out.append((opt.name, args[i + 1]))
            i += 1
        i += 1
    return out


def extra_args_problem(args: list[str]) -> str | None:
    """What is wrong with ``sumo.extra_args`` (None: nothing): unknown options, options the
    co-simulation owns (named), an option given twice."""
    try:
        parsed = parse_sumo_args(args)
    except ValueError as exc:
        return str(exc)
    owned = sorted({name for name, _ in parsed if name in OWNED_OPTIONS})
    if owned:
        return ("options the co-simulation does not set itself; it owns "
                + ", ".join(f"--{n}" for n in owned)
                + " (set them through net, sumo.route_files, sumo.additional_files, seed, "
                  "step_length_s, duration_s, fleet.idle, sumo_dispatch.*, [outputs], world)")
    names = [name for name, _ in parsed]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        return "each option once (given twice: " + ", ".join(f"--{n}" for n in twice) + ")"
    return None


