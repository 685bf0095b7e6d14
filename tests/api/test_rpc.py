"""JSON-RPC 2.0 framing and dispatch (riftd.api.rpc) as pure functions: no socket, no server."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Coroutine

import pytest

from riftd.api import rpc
from riftd.core.contracts import JsonObject


def _strict(data: bytes) -> object:
    def refuse(name: str) -> object:
        raise AssertionError(f"{name} in a reply")

    assert data.endswith(b"\n") and data.count(b"\n") == 1
    return json.loads(data, parse_constant=refuse)


# ----------------------------------------------------------------------------- parsing


def test_parse_line_reads_strict_json() -> None:
    assert rpc.parse_line(b'{"a": [1, 2.5, "x", null, true]}') == {"a": [1, 2.5, "x", None, True]}


@pytest.mark.parametrize(
    ("line", "says"),
    [
        (b'{"id": NaN}', "NaN is not a JSON number"),
        (b'{"id": Infinity}', "Infinity is not a JSON number"),
        (b'{"id": -Infinity}', "-Infinity is not a JSON number"),
        (b"\xff\xfe{}", "not UTF-8 (byte 0"),
        (b"[" * 100_000 + b"]" * 100_000, "nested too deeply"),
        (b'{"id": ' + b"7" * 5000 + b"}", "digits"),
        (b"{this is not json", "Expecting property name"),
        (b'{"a": 1} trailing', "Extra data"),
    ],
    ids=["nan", "infinity", "minus-infinity", "not-utf8", "deep", "5000-digits", "garbage", "trailing"],
)
def test_parse_line_refuses_with_a_reason(line: bytes, says: str) -> None:
    with pytest.raises(ValueError, match=None) as info:
        rpc.parse_line(line)
    assert says in str(info.value)


@pytest.mark.parametrize("id_", ["a", "", 0, -7, 2**62, 1.5, None])
def test_valid_ids(id_: object) -> None:
    assert rpc.valid_id(id_)


@pytest.mark.parametrize("id_", [True, False, [1], {"a": 1}, b"x", float("inf"), float("-inf"), float("nan")])
def test_invalid_ids(id_: object) -> None:
    assert not rpc.valid_id(id_)


# ----------------------------------------------------------------------------- requests

METHODS = ("version", "pose")


def test_a_request_is_read_with_its_params() -> None:
    req = rpc.read_request({"jsonrpc": "2.0", "id": 3, "method": "pose", "params": {"at": 1.0}}, METHODS)
    assert req == rpc.Request(3, "pose", {"at": 1.0}, notification=False)
    note = rpc.read_request({"jsonrpc": "2.0", "method": "version"}, METHODS)
    assert note == rpc.Request(None, "version", {}, notification=True)
    null = rpc.read_request({"jsonrpc": "2.0", "id": "x", "method": "version", "params": None}, METHODS)
    assert isinstance(null, rpc.Request) and null.params == {}


@pytest.mark.parametrize(
    ("req", "reply"),
    [
        ([1], {"id": None, "code": -32600, "message": "invalid request: expected a JSON object"}),
        ("x", {"id": None, "code": -32600, "message": "invalid request: expected a JSON object"}),
        (
            {"jsonrpc": "2.0", "id": True, "method": "version"},
            {"id": None, "code": -32600, "message": "invalid request: id must be a string, a number or null"},
        ),
        (
            {"jsonrpc": "2.0", "id": [1], "method": "version"},
            {"id": None, "code": -32600, "message": "invalid request: id must be a string, a number or null"},
        ),
        (
            {"jsonrpc": "1.0", "id": 4, "method": "version"},
            {
                "id": 4,
                "code": -32600,
                "message": 'invalid request: needs "jsonrpc": "2.0" and a string "method"',
            },
        ),
        (
            {"jsonrpc": "2.0", "id": 5, "method": 7},
            {
                "id": 5,
                "code": -32600,
                "message": 'invalid request: needs "jsonrpc": "2.0" and a string "method"',
            },
        ),
        (
            {"jsonrpc": "2.0", "method": 7},  # without an id, still answered: it is no valid notification
            {
                "id": None,
                "code": -32600,
                "message": 'invalid request: needs "jsonrpc": "2.0" and a string "method"',
            },
        ),
        (
            {"jsonrpc": "2.0", "id": 6, "method": "version", "params": [1]},
            {"id": 6, "code": -32602, "message": "invalid params: expected an object (named params)"},
        ),
    ],
    ids=["list", "string", "bool-id", "list-id", "jsonrpc-1", "method-number", "no-id", "params-list"],
)
def test_malformed_requests_are_answered_with_the_error(req: object, reply: dict[str, object]) -> None:
    got = rpc.read_request(req, METHODS)
    assert got == {
        "jsonrpc": "2.0",
        "id": reply["id"],
        "error": {"code": reply["code"], "message": reply["message"]},
    }


def test_unknown_method_lists_the_known_ones_and_a_notification_gets_nothing() -> None:
    got = rpc.read_request({"jsonrpc": "2.0", "id": 1, "method": "nope"}, METHODS)
    assert got == {
        "jsonrpc": "2.0",
        "id": 1,
        "error": {
            "code": -32601,
            "message": "method not found: nope",
            "data": {"methods": ["pose", "version"]},
        },
    }
    assert rpc.read_request({"jsonrpc": "2.0", "method": "nope"}, METHODS) is None
    assert rpc.read_request({"jsonrpc": "2.0", "method": "pose", "params": [1]}, METHODS) is None


# ----------------------------------------------------------------------------- replies


def test_error_objects_carry_data_only_when_given() -> None:
    assert rpc.error(1, -32000, "no") == {
        "jsonrpc": "2.0",
        "id": 1,
        "error": {"code": -32000, "message": "no"},
    }
    assert rpc.error("a", -32602, "bad", {"key": "k"})["error"] == {
        "code": -32602,
        "message": "bad",
        "data": {"key": "k"},
    }


@pytest.mark.parametrize("id_", [7, "seven", 7.5, None, 2**70])
def test_a_raw_result_is_spliced_in_with_its_id(id_: rpc.JsonId) -> None:
    out = rpc.reply(id_, rpc.RawJson(b'{"t":1.0}'))
    assert isinstance(out, bytes)
    assert _strict(out) == {"jsonrpc": "2.0", "id": id_, "result": {"t": 1.0}}
    assert rpc.reply(id_, [1]) == {"jsonrpc": "2.0", "id": id_, "result": [1]}


def test_dumps_is_compact_strict_json_with_nan_as_null() -> None:
    assert rpc.dumps({"a": [1, 2]}) == b'{"a":[1,2]}\n'
    nan = {"a": math.nan, "b": [math.inf, (1.0, -math.inf)], "c": {"d": math.nan}}
    assert _strict(rpc.dumps(nan)) == {"a": None, "b": [None, [1.0, None]], "c": {"d": None}}
    assert rpc.json_safe((1.0, math.nan)) == [1.0, None]
    assert rpc.json_safe("nan") == "nan"


# ----------------------------------------------------------------------------- dispatch


class Failures:
    def __init__(self) -> None:
        self.seen: list[tuple[str, str]] = []

    def __call__(self, method: str, exc: Exception) -> None:
        self.seen.append((method, repr(exc)))


def _handlers() -> dict[str, rpc.Handler[str]]:
    def echo(ctx: str, params: JsonObject) -> object:
        return {"ctx": ctx, **params}

    def refuse(ctx: str, params: JsonObject) -> object:
        raise rpc.RpcError(-32602, "invalid params: no", {"why": "test"})

    def crash(ctx: str, params: JsonObject) -> object:
        raise KeyError("boom")

    async def later(ctx: str, params: JsonObject) -> object:
        if params.get("fail") == "rpc":
            raise rpc.RpcError(-32000, "not now")
        if params.get("fail") == "crash":
            raise RuntimeError("it broke")
        return rpc.RawJson(b"[1,2]")

    return {"echo": echo, "refuse": refuse, "crash": crash, "later": later}


def _req(method: str, id_: object = 1, **params: object) -> JsonObject:
    req: JsonObject = {"jsonrpc": "2.0", "method": method, "params": params}
    if id_ is not None:
        req["id"] = id_
    return req


def _sync(out: rpc.Reply | Coroutine[object, None, rpc.Reply]) -> rpc.Reply:
    assert not asyncio.iscoroutine(out)
    return out


def _async(out: rpc.Reply | Coroutine[object, None, rpc.Reply]) -> rpc.Reply:
    assert asyncio.iscoroutine(out)
    return asyncio.run(out)


def test_dispatch_answers_results_refusals_and_bugs() -> None:
    failed = Failures()
    h = _handlers()
    assert _sync(rpc.dispatch("c", _req("echo", x=1), h, failed)) == {
        "jsonrpc": "2.0",
        "id": 1,
        "result": {"ctx": "c", "x": 1},
    }
    assert _sync(rpc.dispatch("c", _req("refuse"), h, failed)) == {
        "jsonrpc": "2.0",
        "id": 1,
        "error": {"code": -32602, "message": "invalid params: no", "data": {"why": "test"}},
    }
    crash = _sync(rpc.dispatch("c", _req("crash", id_="q"), h, failed))
    assert crash == {
        "jsonrpc": "2.0",
        "id": "q",
        "error": {"code": -32603, "message": "internal error: KeyError('boom')"},
    }
    assert failed.seen == [("crash", "KeyError('boom')")]  # only the bug is reported


def test_dispatch_runs_notifications_without_answering() -> None:
    failed = Failures()
    h = _handlers()
    for method in ("echo", "refuse", "crash", "nope"):
        assert _sync(rpc.dispatch("c", _req(method, id_=None), h, failed)) is None
    assert failed.seen == [("crash", "KeyError('boom')")]  # executed, though not answered
    assert _async(rpc.dispatch("c", _req("later", id_=None), h, failed)) is None


def test_dispatch_of_an_asynchronous_method_gives_a_coroutine() -> None:
    failed = Failures()
    h = _handlers()
    raw = _async(rpc.dispatch("c", _req("later", id_=9), h, failed))
    assert isinstance(raw, bytes) and _strict(raw) == {"jsonrpc": "2.0", "id": 9, "result": [1, 2]}
    assert _async(rpc.dispatch("c", _req("later", fail="rpc"), h, failed)) == {
        "jsonrpc": "2.0",
        "id": 1,
        "error": {"code": -32000, "message": "not now"},
    }
    assert _async(rpc.dispatch("c", _req("later", fail="crash"), h, failed)) == {
        "jsonrpc": "2.0",
        "id": 1,
        "error": {"code": -32000, "message": "it broke"},
    }
    assert failed.seen == []


# ----------------------------------------------------------------------------- batches


def test_batch_rules() -> None:
    assert rpc.batch_error([], 4) == {
        "jsonrpc": "2.0",
        "id": None,
        "error": {"code": -32600, "message": "invalid request: empty batch"},
    }
    assert rpc.batch_error([1, 2, 3, 4], 4) is None
    over = rpc.batch_error([1] * 5, 4)
    assert over is not None and over["id"] is None
    err = over["error"]
    assert isinstance(err, dict) and err["code"] == -32600 and err["data"] == {"limit": 4, "max_batch": 4}
    assert "a batch of 5 requests is over the limit of 4 ([server] max_batch)" in str(err["message"])


def test_batch_reply_stays_under_its_budget_element_by_element() -> None:
    reqs: list[JsonObject] = [{"id": i} for i in range(6)]
    reqs.append({"id": True})
    big = {"jsonrpc": "2.0", "id": 0, "result": "x" * 300}
    out = rpc.BatchReply(budget=1000)
    for req in reqs:
        out.add(req, rpc.dumps({**big, "id": rpc.request_id(req)}))
    line = out.line()
    assert line is not None
    replies = _strict(line)
    assert isinstance(replies, list) and len(replies) == 7
    assert [r["id"] for r in replies] == [0, 1, 2, 3, 4, 5, None]  # an invalid id is answered as null
    assert [("result" in r) for r in replies] == [True, True, False, False, False, False, False]
    for r in replies[2:]:
        assert r["error"]["code"] == -32602 and "[server] max_reply_bytes" in r["error"]["message"]
        assert r["error"]["data"]["limit"] == 1000 and r["error"]["data"]["size"] > 1000
    assert out.size == len(line)  # the size it keeps is the line's, newline included
    kept = b"[" + b",".join(rpc.dumps(r).rstrip(b"\n") for r in replies[:2]) + b"]\n"
    assert len(kept) <= 1000 < len(kept) + len(rpc.dumps(big))  # the results fill the budget


def test_a_batch_of_notifications_sends_nothing() -> None:
    assert rpc.BatchReply(1000).line() is None
    small = rpc.BatchReply(1000)
    small.add({"id": 1}, {"jsonrpc": "2.0", "id": 1, "result": 1})
    assert small.line() == b'[{"jsonrpc":"2.0","id":1,"result":1}]\n'


def test_an_id_that_overflows_to_infinity_is_an_invalid_request() -> None:
    """``1e400`` decodes to inf: refused (-32600, id null), never answered with a result."""
    got = rpc.read_request(rpc.parse_line(b'{"jsonrpc":"2.0","id":1e400,"method":"version"}'), METHODS)
    assert isinstance(got, dict) and got["id"] is None
    err = got["error"]
    assert isinstance(err, dict) and err["code"] == rpc.INVALID_REQUEST
