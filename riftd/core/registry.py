"""The one plugin registry: named entries of one kind, each an object or a ``"module:attr"`` reference
imported on first use.

Every kind of plugin riftd has is a :class:`Registry`: sensor source schemes
(``riftd.drivers.registry``), motion rig dialects (``riftd.drivers.rig``), pose outputs
(``riftd.outputs``), the ``riftd`` subcommands (``riftd.cli.main``) and the benchmarks
(``riftd.cli.commands.bench``). Adding a plugin is one module and one ``"riftd.x.y:attr"`` line in its
registry's table, or :meth:`Registry.register` from code (tests register toy plugins that way).

A reference is loaded when its entry is first asked for, so building a table imports nothing. What it
names is checked against the registry's kind (a runtime predicate): a wrong object is refused with a
:class:`RegistryError` naming the entry and what it should be, and so is an unknown name, with the
known ones listed. Entries keep their registration order (the order ``riftd --help`` lists commands).
"""

from __future__ import annotations

import importlib
import re
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Generic, TypeGuard, TypeVar

__all__ = ["Registry", "RegistryError", "UnknownEntry", "is_callable"]

T = TypeVar("T")

#: ``package.module:attr`` (the attribute may be dotted: ``module:Class.factory``).
_REF = re.compile(r"^[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*$")


class RegistryError(Exception):
    """An entry that cannot be used: its reference does not import or names the wrong kind of object."""


class UnknownEntry(RegistryError, LookupError):
    """A name no entry has; ``known`` lists the names that have one."""

    def __init__(self, kind: str, name: str, known: list[str]):
        listed = ", ".join(known) if known else "none"
        super().__init__(f"unknown {kind} {name!r}; known: {listed}")
        self.kind, self.name, self.known = kind, name, known


def is_callable(obj: object) -> TypeGuard[Callable[..., object]]:
    """The check for kinds that are functions or classes (what runtime can see of a signature)."""
    return callable(obj)


class _Entry(Generic[T]):
    __slots__ = ("loaded", "ref")

    def __init__(self, ref: str | None, loaded: T | None):
        self.ref, self.loaded = ref, loaded


class Registry(Generic[T]):
    """Named entries of one kind.

    ``kind`` names the kind in messages ("source scheme"); ``check`` is the runtime test an entry's
    object must pass, and ``expected`` says in words what passes it ("a factory(spec, **opts) ->
    SensorSource"). ``entries``: (name, ``"module:attr"``) pairs, in order.
    """

    def __init__(
        self,
        kind: str,
        check: Callable[[object], TypeGuard[T]],
        expected: str,
        entries: Iterable[tuple[str, str]] = (),
    ):
        self.kind, self.expected = kind, expected
        self._check = check
        self._entries: dict[str, _Entry[T]] = {}
        self._lock = threading.Lock()  # first loads may race (a reader thread and a command)
        for name, ref in entries:
            self.register(name, ref)

    def register(self, name: str, entry: T | str) -> None:
        """Add ``name`` (a later registration replaces an earlier one). ``entry``: the object itself
        (checked now) or a ``"module:attr"`` reference (checked when first loaded)."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"a {self.kind} needs a non-empty name, got {name!r}")
        if isinstance(entry, str):
            if not _REF.match(entry):
                raise ValueError(f"{self.kind} {name!r}: {entry!r} is not a 'package.module:attr' reference")
            new: _Entry[T] = _Entry(entry, None)
        else:
            new = _Entry(None, self._checked(name, entry, None))
        with self._lock:
            self._entries[name] = new

    def unregister(self, name: str) -> None:
        """Forget ``name`` (nothing happens when it has no entry)."""
        with self._lock:
            self._entries.pop(name, None)

    def names(self) -> list[str]:
        """The entries' names in registration order."""
        with self._lock:
            return list(self._entries)

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __contains__(self, name: object) -> bool:
        with self._lock:
            return name in self._entries

    def __len__(self) -> int:
        with self._lock:
            return len(self._entries)

    def reference(self, name: str) -> str | None:
        """The ``"module:attr"`` an entry was registered with (None: registered as an object)."""
        return self._entry(name).ref

    def get(self, name: str) -> T:
        """The entry's object, imported and checked on first use; :class:`UnknownEntry` when there is
        none, :class:`RegistryError` when its reference does not import or is of the wrong kind."""
        entry = self._entry(name)
        if entry.loaded is not None:
            return entry.loaded
        assert entry.ref is not None  # an entry has one or the other
        obj = self._checked(name, _load(self.kind, name, entry.ref), entry.ref)
        with self._lock:
            entry.loaded = obj
        return obj

    def _entry(self, name: str) -> _Entry[T]:
        with self._lock:
            entry = self._entries.get(name)
            if entry is None:
                raise UnknownEntry(self.kind, name, list(self._entries))
            return entry

    def _checked(self, name: str, obj: object, ref: str | None) -> T:
        if not self._check(obj):
            where = f"{ref} is" if ref else "the object given is"
            raise RegistryError(f"{self.kind} {name!r}: {where} a {type(obj).__name__}, not {self.expected}")
        return obj


def _load(kind: str, name: str, ref: str) -> object:
    """The object ``"module:attr"`` names."""
    module_name, _, attr = ref.partition(":")
    try:
        obj: object = importlib.import_module(module_name)
    except ImportError as exc:
        raise RegistryError(f"{kind} {name!r}: cannot import {module_name} ({exc})") from exc
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise RegistryError(f"{kind} {name!r}: {ref} does not exist (no attribute {part!r})") from None
    return obj
