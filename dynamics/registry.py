"""A name -> factory registry, shared by every swappable part of the project.

A new strategy, model, controller or estimator is one class plus one ``@REGISTRY.register("name")``
line. The registry gives the class its name (``registry_name``): no second, hand-written ``name``
attribute to keep in step.

Parts from other packages plug in without editing this one: a registry created with an entry-point
``group`` (``auv.strategies``, ``auv.models``, ``auv.controllers``, ``auv.estimators``) loads the
installed distributions' entry points of that group the first time it is asked for a name it does not
have (or for its list of names). An entry point's name is the registry name and its object the class::

    [project.entry-points."auv.strategies"]
    mine = "my_package.strategies:Mine"
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from importlib.metadata import entry_points
from typing import Any, Generic, TypeVar

F = TypeVar("F")  # what is registered: a class (or a factory function)


class UnknownNameError(KeyError):
    """Raised when a name is not in a registry; the message lists the known names."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class PluginError(RuntimeError):
    """An entry point of a registry's group could not be loaded; the message names it."""


def registry_name(obj: Any) -> str:
    """The name a registered class, or an instance of one, was registered under."""
    name = getattr(obj, "registry_name", None)
    if not isinstance(name, str):
        raise TypeError(f"{obj!r} is not a registered part")
    return name


class Registry(Generic[F]):
    """Map a lower-case name to a factory (usually a class).

    >>> R = Registry("colour")
    >>> @R.register("red")
    ... class Red: ...
    >>> R.names(), Red.registry_name
    (('red',), 'red')
    """

    def __init__(self, kind: str, group: str | None = None) -> None:
        self.kind = kind
        self.group = group
        self._items: dict[str, F] = {}
        self._plugins_loaded = group is None

    def register(self, name: str) -> Callable[[F], F]:
        key = name.lower()

        def deco(factory: F) -> F:
            if key in self._items:
                raise ValueError(f"{self.kind} {key!r} is registered twice")
            self._items[key] = factory
            factory.registry_name = key  # type: ignore[attr-defined]
            return factory

        return deco

    def unregister(self, name: str) -> None:
        self._items.pop(name.lower(), None)

    def load_plugins(self, force: bool = False) -> None:
        """Register the entry points of this registry's group (once; ``force`` looks again)."""
        if self.group is None or (self._plugins_loaded and not force):
            return
        self._plugins_loaded = True
        for ep in entry_points(group=self.group):
            key = ep.name.lower()
            if key in self._items:
                continue
            try:
                factory = ep.load()
            except Exception as exc:  # noqa: BLE001 - a broken plugin is named, not a traceback
                raise PluginError(
                    f"{self.group} entry point {ep.name!r} = {ep.value!r} cannot be loaded: {exc}"
                ) from None
            self.register(key)(factory)

    def get(self, name: str) -> F:
        key = name.lower()
        if key not in self._items:
            self.load_plugins()
        try:
            return self._items[key]
        except KeyError:
            known = ", ".join(self.names())
            raise UnknownNameError(f"unknown {self.kind} {name!r} (known: {known})") from None

    def create(self, name: str, *args, **kwargs) -> Any:
        return self.get(name)(*args, **kwargs)  # type: ignore[operator]

    def names(self) -> tuple[str, ...]:
        self.load_plugins()
        return tuple(self._items)

    def select(self, **facts: Any) -> tuple[str, ...]:
        """The names whose class declares every given fact (``CONTROLLERS.select(learned=True)``)."""
        return tuple(n for n in self.names() if all(getattr(self._items[n], k, None) == v for k, v in facts.items()))

    def __contains__(self, name: object) -> bool:
        if not isinstance(name, str):
            return False
        if name.lower() not in self._items:
            self.load_plugins()
        return name.lower() in self._items

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())
