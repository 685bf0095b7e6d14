"""Reading the served JSON objects in the latency tests (imported by module path: tests use importlib mode)."""

from __future__ import annotations


def obj(v: object) -> dict[str, object]:
    """A nested object of a served JSON object (the test fails where it is not one)."""
    assert isinstance(v, dict), v
    return v


def num(v: object) -> float:
    """A number of a served JSON object (the test fails where it is not one)."""
    assert isinstance(v, int | float) and not isinstance(v, bool), v
    return float(v)
