"""The one plugin registry: entries by reference loaded on first use, the kind checked with a clear
error, unknown names refused with the known ones listed, plugins registered from code, and every
registry riftd has keeping its entries legal and loadable."""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable
from typing import TypeGuard, TypeVar

import pytest

from riftd.core.registry import Registry, RegistryError, UnknownEntry, is_callable

T = TypeVar("T")


def _is_int(obj: object) -> TypeGuard[int]:
    return isinstance(obj, int) and not isinstance(obj, bool)


def _ints(*entries: tuple[str, str]) -> Registry[int]:
    return Registry("number", _is_int, "an int", entries)


def test_a_reference_is_imported_only_when_first_asked_for() -> None:
    # riftd.core.tomlschema is imported by riftd.core.errors; a module nothing imports shows laziness
    name = "riftd.drivers.probe.framing"
    sys.modules.pop(name, None)
    reg: Registry[Callable[..., object]] = Registry(
        "codec", is_callable, "a function", [("crc", f"{name}:crc16_ccitt")]
    )
    assert name not in sys.modules  # building the table imports nothing
    crc = reg.get("crc")
    assert name in sys.modules and crc(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE check value
    assert reg.get("crc") is crc  # loaded once
    assert reg.reference("crc") == f"{name}:crc16_ccitt"


def test_a_dotted_attribute_is_followed() -> None:
    reg: Registry[Callable[..., object]] = Registry(
        "loader", is_callable, "a function", [("reg", "riftd.core.registry:Registry.register")]
    )
    assert reg.get("reg") is Registry.register


def test_entries_keep_their_order_and_a_later_registration_replaces() -> None:
    reg = _ints(("b", "math:tau"), ("a", "math:pi"))
    reg.register("c", 3)
    assert list(reg) == reg.names() == ["b", "a", "c"] and len(reg) == 3
    assert "a" in reg and "z" not in reg
    reg.register("c", 4)
    assert reg.names() == ["b", "a", "c"] and reg.get("c") == 4
    reg.unregister("c")
    reg.unregister("never-there")  # forgetting an absent name is not an error
    assert reg.names() == ["b", "a"]


def test_an_unknown_name_lists_the_known_ones() -> None:
    reg = _ints(("one", "math:pi"))
    reg.register("two", 2)
    with pytest.raises(UnknownEntry) as e:
        reg.get("three")
    assert str(e.value) == "unknown number 'three'; known: one, two"
    assert isinstance(e.value, LookupError) and isinstance(e.value, RegistryError)
    assert (e.value.name, e.value.known) == ("three", ["one", "two"])
    with pytest.raises(UnknownEntry, match="known: none"):
        _ints().get("x")


def test_the_kind_is_checked_when_the_reference_is_loaded() -> None:
    reg = _ints(("pi", "math:pi"))  # a float: only loading can tell
    with pytest.raises(RegistryError) as e:
        reg.get("pi")
    assert str(e.value) == "number 'pi': math:pi is a float, not an int"
    with pytest.raises(RegistryError, match="number 'two': the object given is a float, not an int"):
        Registry("number", _is_int, "an int").register("two", 2.0)  # type: ignore[arg-type]  # on purpose


def test_a_reference_that_does_not_load_names_the_entry() -> None:
    reg = _ints(("gone", "riftd.no_such_module:x"), ("typo", "math:tua"))
    with pytest.raises(RegistryError, match=r"number 'gone': cannot import riftd\.no_such_module"):
        reg.get("gone")
    with pytest.raises(RegistryError, match=r"number 'typo': math:tua does not exist \(no attribute 'tua'\)"):
        reg.get("typo")


@pytest.mark.parametrize("ref", ["math", "math:", ":pi", "math:pi:e", "math.:pi", "math:1x", "ma th:pi"])
def test_a_malformed_reference_is_refused_at_registration(ref: str) -> None:
    with pytest.raises(ValueError, match=r"is not a 'package\.module:attr' reference"):
        _ints().register("x", ref)


def test_a_name_is_required() -> None:
    with pytest.raises(ValueError, match="needs a non-empty name"):
        _ints().register("", 1)


def test_concurrent_first_loads_agree() -> None:
    reg: Registry[Callable[..., object]] = Registry(
        "function", is_callable, "a function", [("dumps", "json:dumps")]
    )
    got: list[object] = []
    threads = [threading.Thread(target=lambda: got.append(reg.get("dumps"))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    import json

    assert got == [json.dumps] * 8


def _load_every_entry(reg: Registry[T]) -> None:
    for name in reg:
        assert reg.get(name) is not None, (reg.kind, name)


def test_every_riftd_registry_loads_each_entry() -> None:
    """The tables name real objects of the right kind (a typo in a reference fails here, not in use)."""
    from riftd.drivers.registry import SCHEMES
    from riftd.drivers.rig import DIALECTS

    from riftd.cli.commands.bench import BENCHES
    from riftd.cli.main import COMMANDS
    from riftd.outputs import OUTPUTS

    _load_every_entry(BENCHES)
    _load_every_entry(COMMANDS)
    _load_every_entry(SCHEMES)
    _load_every_entry(DIALECTS)
    _load_every_entry(OUTPUTS)
    assert list(COMMANDS)[:3] == ["run", "replay", "record"]  # help order
    assert set(OUTPUTS) == {"opentrack", "osc", "vrpn"} and set(DIALECTS) == {"grbl", "servo"}
    assert set(SCHEMES) >= {"dk2", "replay"}
