"""JSON-RPC 2.0 as the socket speaks it (docs/api.md, "Errors"): parsing a line, checking a request and
its id, dispatching it to a handler, and building replies, errors and a batch's bounded reply.

Pure functions over bytes and JSON values: no socket and no event loop (a handler may return a
coroutine; :func:`dispatch` then returns one that gives the reply), so every framing rule is testable
on its own.
"""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Callable, Collection, Coroutine, Mapping
from dataclasses import dataclass
from typing import TypeGuard, TypeVar

from riftd.core.contracts import JsonObject

__all__ = [
    "INTERNAL_ERROR",
    "INVALID_PARAMS",
    "INVALID_REQUEST",
    "LINE_TOO_LONG",
    "METHOD_NOT_FOUND",
    "PARSE_ERROR",
    "PERMISSION_DENIED",
    "SERVER_ERROR",
    "TOO_MANY_CLIENTS",
    "BatchReply",
    "Handler",
    "JsonId",
    "Limits",
    "RawJson",
    "Reply",
    "Request",
    "RpcError",
    "batch_error",
    "dispatch",
    "dumps",
    "error",
    "json_safe",
    "parse_line",
    "read_request",
    "reply",
    "reply_too_large",
    "request_id",
    "valid_id",
]

PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS, INTERNAL_ERROR = (
    -32700,
    -32600,
    -32601,
    -32602,
    -32603,
)
SERVER_ERROR, PERMISSION_DENIED, TOO_MANY_CLIENTS, LINE_TOO_LONG = -32000, -32001, -32002, -32003

#: A request id as JSON-RPC 2.0 allows it (a bool is not a number here, though Python thinks so).
JsonId = str | int | float | None
#: What goes back for one request: an object to serialise, bytes already serialised (with the
#: newline), or None (a notification, which is never answered).
Reply = JsonObject | bytes | None


@dataclass
class Limits:
    """The framing limits of ``[server]``; one instance is shared by the connections and the methods,
    so a change applies to the next request."""

    max_line_bytes: int
    max_batch: int
    max_reply_bytes: int


class RawJson:
    """A result already serialised to JSON bytes."""

    __slots__ = ("data",)

    def __init__(self, data: bytes):
        self.data = data


class RpcError(Exception):
    """A handler's refusal: answered as the error object ``{code, message, data}``."""

    def __init__(self, code: int, message: str, data: object = None):
        super().__init__(message)
        self.code, self.message, self.data = code, message, data


def json_safe(v: object) -> object:
    """``v`` with every NaN/Inf float replaced by None: strict JSON has no such numbers."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [json_safe(x) for x in v]
    return v


def dumps(obj: object) -> bytes:
    """One line of strict JSON (compact, newline-terminated); NaN and Inf go out as null."""
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:  # NaN/Inf somewhere: JSON has no such numbers, send null instead
        text = json.dumps(json_safe(obj), separators=(",", ":"))
    return text.encode() + b"\n"


def error(id_: JsonId, code: int, message: str, data: object = None) -> JsonObject:
    err: JsonObject = {"code": code, "message": message}
    if data is not None:
        err["data"] = data
    return {"jsonrpc": "2.0", "id": id_, "error": err}


def reply(id_: JsonId, result: object) -> JsonObject | bytes:
    """The reply to a request: an object to serialise, or bytes when the result is pre-serialised (the
    pose hot path: spliced in, not encoded again; an integer id, the usual kind, without json)."""
    if isinstance(result, RawJson):
        ident = b"%d" % id_ if type(id_) is int else json.dumps(id_).encode()
        return b'{"jsonrpc":"2.0","id":%s,"result":%s}\n' % (ident, result.data)
    return {"jsonrpc": "2.0", "id": id_, "result": result}


def _no_constant(name: str) -> object:
    raise ValueError(f"{name} is not a JSON number")


# Made once: json.loads with any option builds a new decoder on every call.
_DECODER = json.JSONDecoder(parse_constant=_no_constant)


def parse_line(line: bytes) -> object:
    """One request line -> a JSON value; ValueError says what is wrong. Strict JSON: no NaN or
    Infinity (a reply echoing such an id would not be JSON), bounded nesting, bounded integers."""
    try:
        value: object = _DECODER.decode(line.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 (byte {exc.start}: {exc.reason})") from None
    except RecursionError:
        raise ValueError("nested too deeply") from None
    except ValueError as exc:  # JSONDecodeError, and int() refusing a number of thousands of digits
        raise ValueError(str(exc)) from None
    return value


def valid_id(id_: object) -> TypeGuard[JsonId]:
    """A string, a number or null (JSON-RPC 2.0, section 4). A number the decoder could only hold as
    an infinity (``1e400``) is no number JSON can echo back, so it is refused like any other bad id."""
    if isinstance(id_, float):
        return math.isfinite(id_)
    return id_ is None or (isinstance(id_, str | int) and not isinstance(id_, bool))


def request_id(req: object) -> JsonId:
    """The id to answer ``req`` with: its own when it has a valid one, else null."""
    id_ = req.get("id") if isinstance(req, dict) else None
    return id_ if valid_id(id_) else None


@dataclass(frozen=True)
class Request:
    """A well-formed request for a known method."""

    id: JsonId
    method: str
    params: JsonObject
    notification: bool  # no "id": executed, never answered

    def answer(self, result: object) -> Reply:
        return None if self.notification else reply(self.id, result)

    def refuse(self, code: int, message: str, data: object = None) -> Reply:
        return None if self.notification else error(self.id, code, message, data)


def read_request(req: object, methods: Collection[str]) -> Request | Reply:
    """``req`` as a :class:`Request`, or the reply that refuses it (None: a notification whose method
    or params are wrong gets no answer). A request that is not a JSON-RPC 2.0 object, or whose id is
    not a string, number or null, is answered even without an id: it cannot be told from a notification."""
    if not isinstance(req, dict):
        return error(None, INVALID_REQUEST, "invalid request: expected a JSON object")
    id_ = req.get("id")
    notification = "id" not in req
    if not valid_id(id_):
        return error(None, INVALID_REQUEST, "invalid request: id must be a string, a number or null")
    method = req.get("method")
    if req.get("jsonrpc") != "2.0" or not isinstance(method, str):
        return error(id_, INVALID_REQUEST, 'invalid request: needs "jsonrpc": "2.0" and a string "method"')
    if method not in methods:
        if notification:
            return None
        return error(id_, METHOD_NOT_FOUND, f"method not found: {method}", {"methods": sorted(methods)})
    params = req.get("params", {})
    if params is None:
        params = {}
    if not isinstance(params, dict):
        return (
            None
            if notification
            else error(id_, INVALID_PARAMS, "invalid params: expected an object (named params)")
        )
    return Request(id_, method, params, notification)


C = TypeVar("C")
#: A method: (the caller's connection, the params) -> the result, or a coroutine giving it.
Handler = Callable[[C, JsonObject], object]


def dispatch(
    ctx: C,
    req: object,
    handlers: Mapping[str, Handler[C]],
    on_failure: Callable[[str, Exception], None],
) -> Reply | Coroutine[object, None, Reply]:
    """One request value -> its reply, or a coroutine giving it (an asynchronous method). A handler's
    :class:`RpcError` is its error object; any other exception is a bug: ``on_failure(method, exc)``
    and -32603 (from a coroutine: -32000 with the exception's message)."""
    request = read_request(req, handlers)
    if not isinstance(request, Request):
        return request
    try:
        result = handlers[request.method](ctx, request.params)
    except RpcError as exc:
        return request.refuse(exc.code, exc.message, exc.data)
    except Exception as exc:
        on_failure(request.method, exc)
        return request.refuse(INTERNAL_ERROR, f"internal error: {exc!r}")
    if asyncio.iscoroutine(result):
        return _await_reply(request, result)
    return request.answer(result)


async def _await_reply(request: Request, coro: Coroutine[object, None, object]) -> Reply:
    try:
        result = await coro
    except RpcError as exc:
        return request.refuse(exc.code, exc.message, exc.data)
    except Exception as exc:
        return request.refuse(SERVER_ERROR, str(exc))
    return request.answer(result)


def batch_error(batch: list[object], limit: int) -> JsonObject | None:
    """The error for a batch refused whole (empty, or longer than ``[server] max_batch``), or None."""
    if not batch:
        return error(None, INVALID_REQUEST, "invalid request: empty batch")
    if len(batch) > limit:
        return error(
            None,
            INVALID_REQUEST,
            f"invalid request: a batch of {len(batch)} requests is over the limit of {limit} "
            "([server] max_batch); send fewer per batch",
            {"limit": limit, "max_batch": limit},
        )
    return None


def reply_too_large(id_: JsonId, size: int, budget: int) -> JsonObject:
    return error(
        id_,
        INVALID_PARAMS,
        f"invalid params: the reply would be {size} bytes, over the limit of {budget} "
        "([server] max_reply_bytes); ask for less (e.g. a smaller frames last, fewer per batch)",
        {"limit": budget, "size": size},
    )


class BatchReply:
    """A batch's reply, one JSON array on one line, kept under ``budget`` bytes: an element that would
    take it past the budget is replaced by an error naming the limit (with that element's id)."""

    def __init__(self, budget: int):
        self.budget = budget
        self.parts: list[bytes] = []
        self.size = 2  # the brackets

    def add(self, req: object, out: JsonObject | bytes) -> None:
        data = (out if isinstance(out, bytes) else dumps(out)).rstrip(b"\n")
        if self.size + len(data) + 1 > self.budget:
            data = dumps(reply_too_large(request_id(req), self.size + len(data) + 1, self.budget)).rstrip(
                b"\n"
            )
        self.size += len(data) + 1
        self.parts.append(data)

    def line(self) -> bytes | None:
        """The whole reply, or None when every element was a notification (nothing is sent)."""
        return b"[" + b",".join(self.parts) + b"]\n" if self.parts else None
