"""One registry class for every extension point (plants, tasks): a name -> entry mapping that refuses duplicates.

A registry is filled by the modules that define its entries: each module registers what it
defines when it is imported. The registry imports those modules itself, on the first
lookup (``loader``), so that importing the registry never imports the entries and an entry's
module may import the registry without an import cycle (pc-gym's ``models/_registry.py``
refuses a second model of the same name in the same way).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import Generic, TypeVar

__all__ = ["Registry"]

T = TypeVar("T")


class Registry(Mapping[str, T], Generic[T]):
    """``name -> entry``, loaded on first use; :meth:`register` raises on a name taken.

    Args:
        kind: what an entry is ("task", "plant"), named in errors.
        loader: imports the modules that register the entries (called once, on first lookup).

    Example:
        >>> plants = Registry("plant", loader=lambda: None)
        >>> plants.register("tank", object())
        >>> plants.register("tank", object())
        Traceback (most recent call last):
        ...
        KeyError: "plant 'tank' is already registered"
    """

    def __init__(self, kind: str, loader: Callable[[], None]) -> None:
        self.kind = kind
        self._loader = loader
        self._entries: dict[str, T] = {}
        self._loaded = False

    def _load(self) -> None:
        if not self._loaded:
            self._loaded = True  # first: a module being loaded may look entries up
            try:
                self._loader()
            except BaseException:
                self._loaded = False  # a failed import is raised again at the next lookup
                raise

    def register(self, name: str, entry: T) -> None:
        if name in self._entries:
            raise KeyError(f"{self.kind} {name!r} is already registered")
        self._entries[name] = entry

    def get_entry(self, name: str) -> T:
        """The entry ``name``; a ValueError names the registered ones."""
        self._load()
        if name not in self._entries:
            raise ValueError(f"{self.kind} {name!r} is not known; registered {self.kind}s: {sorted(self._entries)}")
        return self._entries[name]

    def __getitem__(self, name: str) -> T:
        self._load()
        return self._entries[name]

    def __iter__(self) -> Iterator[str]:
        self._load()
        return iter(dict(self._entries))

    def __len__(self) -> int:
        self._load()
        return len(self._entries)
