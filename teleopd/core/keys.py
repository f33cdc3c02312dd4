"""
Typed keys for shared resources (the pattern of aiohttp's ``web.AppKey``).

A :class:`Key` names one resource and carries its type, so ``resources[ZENOH_SESSION]`` is typed
without a cast and without attributes bolted onto a shared object.  Keys are defined next to the
code that owns the resource (the zenoh link defines the session key, the simulator its model key);
the composition root fills a :class:`Resources` map and hands each consumer what it needs.
"""

from __future__ import annotations

from typing import Generic, TypeVar, cast

T = TypeVar("T")


class Key(Generic[T]):
    """Identity of one typed resource; compared by identity, named for messages."""

    __slots__ = ("name", "type_name")

    def __init__(self, name: str, type_name: str = "") -> None:
        self.name = name
        self.type_name = type_name

    def __repr__(self) -> str:
        return f"Key({self.name!r})"


class MissingResource(LookupError):
    """A consumer asked for a resource the composition root did not provide."""


class Resources:
    """A map of typed resources (``Key[T]`` -> ``T``), filled by the composition root."""

    def __init__(self) -> None:
        self._items: dict[object, object] = {}

    def __getitem__(self, key: Key[T]) -> T:
        if key not in self._items:
            raise MissingResource(f"no resource {key.name!r} was provided; provided: "
                                  + (", ".join(sorted(k.name for k in self._items if isinstance(k, Key))) or "none"))
        return cast(T, self._items[key])

    def __setitem__(self, key: Key[T], value: T) -> None:
        if key in self._items:
            raise ValueError(f"resource {key.name!r} provided twice")
        self._items[key] = value

    def __contains__(self, key: object) -> bool:
        return key in self._items

    def get(self, key: Key[T]) -> T | None:
        """The resource, or None when it was not provided (optional resources)."""
        return cast("T | None", self._items.get(key))

    def names(self) -> list[str]:
        return sorted(k.name for k in self._items if isinstance(k, Key))
