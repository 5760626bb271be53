"""The wire format of ``motvla serve``: openpi's websocket policy protocol.

Every message is one binary websocket frame of msgpack, numpy arrays packed as openpi's ``msgpack_numpy`` packs them
(``{"__ndarray__": True, "data": <bytes>, "dtype": <str>, "shape": <list>}``, numpy scalars as ``__npgeneric__``), so
that ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` talks to the server unchanged and our client
talks to an openpi server. On connect the server sends its metadata; then each request gets one reply. An error is
a text frame (openpi's client raises it as a ``RuntimeError``); the connection stays open.

Decoding refuses what a peer could use to make the server misbehave: object and void dtypes (no pickle), a shape
whose size disagrees with the bytes, and nesting deeper than :data:`MAX_DEPTH`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

MAX_DEPTH = 16
_ND, _NG = b"__ndarray__", b"__npgeneric__"


class ProtocolError(ValueError):
    """A message that is not the protocol's msgpack (named in the error reply)."""


def _pack(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind in "VOc":
        raise TypeError(f"arrays of dtype {obj.dtype} are not sent (object, void and complex dtypes)")
    if isinstance(obj, np.ndarray):
        return {
            _ND: True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": obj.shape,
        }
    if isinstance(obj, np.generic):
        return {_NG: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(
        f"cannot send a {type(obj).__name__} (numbers, strings, bytes, lists, dicts and numpy arrays)"
    )


def _dtype(s: Any) -> np.dtype:
    try:
        dt = np.dtype(s.decode() if isinstance(s, bytes) else s)
    except TypeError as e:
        raise ProtocolError(f"unknown array dtype {s!r}") from e
    if dt.kind in "VOc":
        raise ProtocolError(f"arrays of dtype {dt} are refused (object, void and complex dtypes)")
    return dt


def _unpack(obj: dict) -> Any:
    if _ND in obj:
        dt = _dtype(obj.get(b"dtype"))
        shape = obj.get(b"shape")
        data = obj.get(b"data")
        if not isinstance(data, bytes) or not isinstance(shape, list | tuple):
            raise ProtocolError("an array needs bytes 'data' and a 'shape' list")
        if any(not isinstance(d, int) or d < 0 for d in shape):
            raise ProtocolError(f"bad array shape {list(shape)}")
        if int(np.prod(shape, dtype=np.int64)) * dt.itemsize != len(data):
            raise ProtocolError(
                f"an array of shape {list(shape)} and dtype {dt} does not hold {len(data)} bytes"
            )
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if _NG in obj:
        return _dtype(obj.get(b"dtype")).type(obj.get(b"data"))
    return obj


def packb(obj: Any) -> bytes:
    import msgpack

    return msgpack.packb(obj, default=_pack)


def unpackb(data: bytes) -> Any:
    import msgpack

    try:
        obj = msgpack.unpackb(data, object_hook=_unpack, max_array_len=1 << 20, max_map_len=1 << 16)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack's own errors (truncated, extra data, bad type)
        raise ProtocolError(f"the message is not msgpack ({type(e).__name__}: {e})") from e
    _check_depth(obj, 0)
    return obj


def _check_depth(obj: Any, depth: int) -> None:
    if depth > MAX_DEPTH:
        raise ProtocolError(f"the message nests deeper than {MAX_DEPTH} levels")
    if isinstance(obj, dict):
        for v in obj.values():
            _check_depth(v, depth + 1)
    elif isinstance(obj, list | tuple):
        for v in obj:
            _check_depth(v, depth + 1)
