"""Policies: how a partially occupied taxi is routed to its rider's destination.

A policy is one object behind :class:`RoutingPolicy`. At each step the controller asks it, on
plain data, for the route of every taxi that just picked up its first rider (and, every
``replan_interval_s``, of every partially occupied taxi again); it answers with a
:class:`cosim.planning.Route`. It never touches the world: the controller applies the routes of
the whole step at once. ``pools`` says whether the matcher may give its taxis a second rider and
``match_order`` which taxis a sharing request tries first (None: the scenario's
``matching.order``). The matching rule itself (FCFS, T_w, T_m, the detour rule) is the
scenario's.

Built-in policies are registered under their names (:data:`BUILTIN`): ``proposed`` (the paper's
planner), ``proposed-aware``, ``shortest`` and ``noshare``; SUMO's own dispatchers
(``sumo-*``) are not routing policies (SUMO matches and routes; :mod:`cosim.native`). A user's
own policy is named ``path/to/file.py:Name`` or ``package.module:Name``; its settings are the
fields of its nested dataclass ``Settings``, set as ``policy.<field>`` (``--set
policy.threshold_km=3``; ``[policy_settings]`` in a scenario file). See "Write your own policy"
in docs/design.md and ``examples/policies/``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from cosim.kinds import MatchOrder, Policy
from cosim.planning import PlanView, Route, RouteAsk, planned_route, pool_slack_m, shortest_route
from sumo_net.network import Network


class PolicyError(ValueError):
    """A policy named by the user cannot be loaded or does not satisfy the protocol (one line:
    the file or module, the name, what was expected)."""


@dataclass(frozen=True, kw_only=True)
class PolicyEnv:
    """What a policy may set itself up with, once before the run: the network, the scenario's
    ``[planner]`` settings, and a factory for the paper's route planner with those settings
    (``aware``: with the detour price and budget-aware attraction of ``proposed-aware``)."""

    net: Network
    planner_settings: Any
    make_planner: Callable[[bool], Any]


@runtime_checkable
class RoutingPolicy(Protocol):
    """The policy protocol (module docstring)."""

    #: the matcher may give this policy's partially occupied taxis a second rider
    pools: bool
    #: plan every partially occupied taxi again this often (s); 0: never
    replan_interval_s: float
    #: which taxis a sharing request tries first; None: the scenario's ``matching.order``
    match_order: MatchOrder | None

    def bind(self, env: PolicyEnv) -> None:
        """Set up before the run (e.g. build a planner); called once."""

    def route(self, ask: RouteAsk, view: PlanView) -> Route:
        """The route of ``ask``'s taxi from where it is to its rider's drop-off."""


class BasePolicy:
    """Defaults for a policy: pools, never re-plans, the scenario's match order, no set-up."""

    pools: bool = True
    replan_interval_s: float = 0.0
    match_order: MatchOrder | None = None

    def bind(self, env: PolicyEnv) -> None:
        return None

    def route(self, ask: RouteAsk, view: PlanView) -> Route:
        raise NotImplementedError


class Shortest(BasePolicy):
    """``shortest``: the shortest drivable route; pooling allowed."""

    def route(self, ask: RouteAsk, view: PlanView) -> Route:
        return shortest_route(ask, view)


class NoShare(Shortest):
    """``noshare``: the shortest route; the matcher never pools."""

    pools = False


class Proposed(BasePolicy):
    """``proposed``: the paper's planner (max probability of a second pickup) within the
    rider's budget."""

    aware = False

    def __init__(self) -> None:
        self.planner: Any = None

    def bind(self, env: PolicyEnv) -> None:
        self.planner = env.make_planner(self.aware)

    def route(self, ask: RouteAsk, view: PlanView) -> Route:
        return planned_route(ask, view, self.planner)


class ProposedAware(Proposed):
    """``proposed-aware``: the planner with a detour price and budget-aware attraction,
    planned again every ``planner.replan_interval_s`` (design notes "proposed-aware")."""

    aware = True

    def bind(self, env: PolicyEnv) -> None:
        super().bind(env)
        self.replan_interval_s = float(env.planner_settings.replan_interval_s)
        self.budget_aware = bool(self.planner.params.budget_aware)

    def route(self, ask: RouteAsk, view: PlanView) -> Route:
        options = {"pool_slack_m": pool_slack_m(ask, view)} if self.budget_aware else {}
        return planned_route(ask, view, self.planner, **options)


#: the built-in routing policies, by name
BUILTIN: dict[Policy, type[BasePolicy]] = {
    Policy.PROPOSED: Proposed, Policy.PROPOSED_AWARE: ProposedAware,
    Policy.SHORTEST: Shortest, Policy.NOSHARE: NoShare}


def is_reference(name: str) -> bool:
    """Whether ``name`` names a user's policy (``file.py:Name`` or ``module:Name``)."""
    return ":" in name


def _split(reference: str) -> tuple[str, str]:
    where, _, name = reference.rpartition(":")
    if not where or not name.isidentifier():
        raise PolicyError(f"policy {reference!r}: expected path/to/file.py:Name or "
                          "package.module:Name (Name a class of that file or module)")
    return where, name


def _module(where: str, reference: str) -> Any:
    if where.endswith(".py"):
        path = Path(where)
        if not path.is_file():
            raise PolicyError(f"policy file {where} not found (policy {reference!r})")
        key = "ridepool_policy_" + hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:12]
        if key in sys.modules:
            return sys.modules[key]
        spec = importlib.util.spec_from_file_location(key, path)
        if spec is None or spec.loader is None:
            raise PolicyError(f"policy file {where} cannot be imported (policy {reference!r})")
        module = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(module)
        except SyntaxError as exc:
            raise PolicyError(f"policy file {where} has a syntax error at line {exc.lineno}: "
                              f"{exc.msg}") from None
        except Exception as exc:
            raise PolicyError(f"policy file {where} failed to import: "
                              f"{type(exc).__name__}: {exc}") from None
        sys.modules[key] = module
        return module
    try:
        return importlib.import_module(where)
    except SyntaxError as exc:
        raise PolicyError(f"policy module {where} has a syntax error in {exc.filename} at line "
                          f"{exc.lineno}: {exc.msg}") from None
    except ImportError as exc:
        raise PolicyError(f"policy module {where} cannot be imported ({exc}); expected "
                          "path/to/file.py:Name or an importable package.module:Name") from None


def policy_class(name: str) -> type:
    """The class a policy name stands for: a built-in, or a user's class checked against the
    protocol (:class:`PolicyError` names the file, the name and what is missing)."""
    if not is_reference(name):
        try:
            return BUILTIN[Policy(name)]
        except (ValueError, KeyError):
            known = ", ".join(p.value for p in BUILTIN)
            raise PolicyError(f"policy {name!r}: expected one of {known}, a sumo-* dispatcher "
                              "or path/to/file.py:Name") from None
    where, attr = _split(name)
    module = _module(where, name)
    cls = getattr(module, attr, None)
    if cls is None:
        found = sorted(n for n, v in vars(module).items()
                       if isinstance(v, type) and callable(getattr(v, "route", None)))
        raise PolicyError(f"policy {name!r}: {where} has no {attr!r} "
                          f"(policy classes found there: {', '.join(found) or 'none'})")
    if not isinstance(cls, type):
        raise PolicyError(f"policy {name!r}: {attr} in {where} is a {type(cls).__name__}, "
                          "expected a class")
    missing = [a for a in ("pools", "replan_interval_s", "match_order", "bind", "route")
               if not hasattr(cls, a)]
    if missing:
        raise PolicyError(f"policy {name!r}: class {attr} in {where} does not satisfy the "
                          f"policy protocol (cosim.policy.RoutingPolicy): it lacks "
                          f"{', '.join(missing)} (subclass cosim.policy.BasePolicy for the "
                          "defaults)")
    if not callable(getattr(cls, "route", None)):
        raise PolicyError(f"policy {name!r}: {attr}.route in {where} is not a method")
    settings = getattr(cls, "Settings", None)
    if settings is not None and not dataclasses.is_dataclass(settings):
        raise PolicyError(f"policy {name!r}: {attr}.Settings in {where} must be a dataclass "
                          "(its fields are the policy's settings)")
    return cls


def settings_class(name: str) -> Any:
    """The dataclass of a policy's own settings (``policy.<field>``), or None."""
    return getattr(policy_class(name), "Settings", None)


def source_digest(name: str) -> str:
    """sha256 of a user policy's file (a module's file for ``module:Name``); empty for a
    built-in: run ids hash it, so that editing a policy changes its runs' ids."""
    if not is_reference(name):
        return ""
    where, _ = _split(name)
    path: Path | None = Path(where) if where.endswith(".py") else None
    if path is None:
        spec = importlib.util.find_spec(where)
        path = Path(spec.origin) if spec is not None and spec.origin else None
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest() if path else ""
    except OSError:
        return ""


def label(name: str) -> str:
    """The policy's name in run ids and folder names: a built-in's own, a user class's name."""
    return name if not is_reference(name) else _split(name)[1]


def make_policy(name: str, settings: dict[str, Any], env: PolicyEnv) -> RoutingPolicy:
    """The policy ``name`` set up for a run, with its own ``settings`` (already validated)."""
    cls = policy_class(name)
    settings_type = getattr(cls, "Settings", None)
    try:
        policy = cls(settings_type(**settings)) if settings_type is not None else cls()
    except Exception as exc:
        raise PolicyError(f"policy {name!r}: {cls.__name__}(...) failed: "
                          f"{type(exc).__name__}: {exc}") from None
    if not isinstance(policy, RoutingPolicy):
        raise PolicyError(f"policy {name!r}: an instance of {cls.__name__} does not satisfy "
                          "the policy protocol (pools, replan_interval_s, match_order, bind, "
                          "route)")
    policy.bind(env)
    return policy
