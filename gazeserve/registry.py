"""The plugin registry: components found through entry points, imported only when used.

Two entry-point groups, ``gazeserve.drivers`` and ``gazeserve.pipelines`` (as python-can's
``can.interface``): a lab's own package adds a line to its ``pyproject.toml`` and its component
appears here. Listing plugins never imports them, so one broken or SDK-less plugin cannot break
the registry; loading one that fails raises :class:`PluginError` saying why.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points

from gazeserve.component import Component

GROUPS = ("gazeserve.drivers", "gazeserve.pipelines")


class PluginError(LookupError):
    """A plugin that is unknown, fails to import, or is not a Component."""


@dataclass(frozen=True)
class PluginInfo:
    name: str
    group: str
    target: str


#: Components registered in-process (embedding, tests); they shadow entry points of the same name.
_registered: dict[str, type[Component]] = {}


def register(name: str, cls: type[Component]) -> None:
    """Register a component class under ``name`` for this process (no packaging needed)."""
    if not (isinstance(cls, type) and issubclass(cls, Component)):
        raise PluginError(f"{cls!r} is not a gazeserve Component")
    _registered[name] = cls


def unregister(name: str) -> None:
    _registered.pop(name, None)


def _entry_points() -> dict[str, EntryPoint]:
    found: dict[str, EntryPoint] = {}
    for group in GROUPS:
        for ep in entry_points(group=group):
            found.setdefault(ep.name, ep)
    return found


def available() -> list[PluginInfo]:
    """Every installed plugin, sorted by group and name, without importing any of them."""
    return sorted(
        (PluginInfo(ep.name, ep.group, ep.value) for ep in _entry_points().values()),
        key=lambda p: (p.group, p.name),
    )


def load(name: str) -> type[Component]:
    """Import and return the component class registered as ``name``."""
    if name in _registered:
        return _registered[name]
    eps = _entry_points()
    ep = eps.get(name)
    if ep is None:
        known = ", ".join(sorted(set(eps) | set(_registered))) or "none"
        raise PluginError(f"unknown plugin {name!r}; installed plugins: {known}")
    try:
        cls = ep.load()
    except Exception as e:
        raise PluginError(f"plugin {name!r} ({ep.value}) failed to import: {type(e).__name__}: {e}") from e
    if not (isinstance(cls, type) and issubclass(cls, Component)):
        raise PluginError(f"plugin {name!r} ({ep.value}) is not a gazeserve Component")
    return cls
