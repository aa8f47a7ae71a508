"""Components found by name: the tile sources (:data:`datasets_tools.sources.SOURCES`) and the dataset
readers (:data:`datasets_tools.readers.READERS`).

A :class:`Registry` is a dict from name to component that refuses a second, different component under a
name already taken and says which names it knows when asked for one it does not. The built-in components
are registered in their package's ``__init__``; a user's own one the same way (one call), in a script
that then runs ``datasets_tools.cli.main``, whose ``build --source`` / ``--dataset`` then accept its name.
"""

from __future__ import annotations

from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(dict[str, T], Generic[T]):
    """Components by name; ``kind`` ("tile source", "dataset") names them in errors."""

    def __init__(self, kind: str) -> None:
        super().__init__()
        self.kind = kind

    def register(self, name: str, component: T) -> T:
        """Register ``component`` under ``name`` and return it; registering the same one again is a no-op,
        another one under a taken name a ``ValueError``."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.kind} needs a non-empty name, got {name!r}")
        if name in self and self[name] is not component:
            raise ValueError(f"{self.kind} {name!r} is already registered ({self[name]!r}); "
                             f"unregister it first or pick another name")
        self[name] = component
        return component

    def unregister(self, name: str) -> T:
        """Remove ``name`` and return what was registered under it."""
        return self.pop(name)

    def lookup(self, name: str) -> T:
        """The component registered under ``name``; ``ValueError`` listing the known names if none is."""
        if name not in self:
            raise ValueError(f"unknown {self.kind} {name!r}; known {self.kind}s: {', '.join(sorted(self))}")
        return self[name]
