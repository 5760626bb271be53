"""The wire format of ``motvla serve``: openpi's websocket policy protocol.

Every message is one binary websocket frame of msgpack, numpy arrays packed as openpi's ``msgpack_numpy`` packs them
(``{"__ndarray__": True, "data": <bytes>, "dtype": <str>, "shape": <list>}``, numpy scalars as ``__npgeneric__``), so
that ``openpi_client.websocket_client_policy.WebsocketClientPolicy`` talks to the server unchanged and our client
talks to an openpi server. On connect the server sends its metadata; then each request gets one reply. An error is
a text frame (openpi's client raises it as a ``RuntimeError``); the connection stays open.

Decoding refuses what a peer could use to make the server misbehave: object and void dtypes (no pickle), a shape
whose size disagrees with the bytes, more than :data:`MAX_OBJECTS` objects and nesting deeper than :data:`MAX_DEPTH`.
The last two are checked on the bytes before msgpack builds anything (:func:`scan`): msgpack's own limits bound one
array or map, not how many there are, so 15 MiB of nested empty arrays would otherwise become 15 million Python lists
(1.5 GiB, seconds of work holding the GIL).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from motvla.core.errors import ConfigError

MAX_DEPTH = 16
"""A request nests 3 levels (request -> array -> shape list; dialogue -> conversation -> message)."""
MAX_OBJECTS = 1 << 12
"""4,096 msgpack objects a message. A request is a few arrays (about 15 objects each) and strings, a conversation a
few hundred messages (5 each); this leaves room for a state sent as a plain list of numbers (up to 4,000 of them;
a numpy array of any size is one object). Checking costs at most about 1.5 ms (:func:`scan`, pure Python, stopping
at the limit), which bounds what any message can cost the server's one worker; 16,384 cost 5 ms and let a client
sending them back to back double another client's step time."""
_ND, _NG = b"__ndarray__", b"__npgeneric__"


class ProtocolError(ValueError):
    """A message that is not the protocol's msgpack (named in the error reply)."""


TOKEN_HINT = "make one with `python -c 'import secrets; print(secrets.token_urlsafe(32))'`"


def check_token(token: str | None) -> None:
    """Refuses a shared token that cannot travel in the ``Authorization`` header unchanged: it must be printable
    ASCII without spaces. HTTP headers are bytes; websockets sends and reads other characters as ISO-8859-1, other
    clients as UTF-8, so a non-ASCII token would match for some clients and never for others."""
    if token is None:
        return
    if not isinstance(token, str) or not token or not all("!" <= ch <= "~" for ch in token):
        what = "empty" if token == "" else "not printable ASCII without spaces"
        raise ConfigError(
            f"the token (--token or $MOTVLA_SERVE_TOKEN) is {what}: it travels in an HTTP header, so it must be "
            f"letters, digits and ASCII punctuation; {TOKEN_HINT}"
        )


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


def unpackb(data: bytes, max_objects: int = MAX_OBJECTS, max_depth: int = MAX_DEPTH) -> Any:
    """Decodes one message; raises :class:`ProtocolError` for one that is not the protocol's (named)."""
    import msgpack

    scan(data, max_objects, max_depth)
    try:
        obj = msgpack.unpackb(data, object_hook=_unpack, max_array_len=max_objects, max_map_len=max_objects,
                              max_ext_len=0)  # fmt: skip
    except ProtocolError:
        raise
    except Exception as e:  # msgpack's own errors (truncated, extra data, bad type)
        raise ProtocolError(f"the message is not msgpack ({type(e).__name__}: {e})") from e
    return obj


# What follows a msgpack type byte (the msgpack spec's formats): a fixed number of bytes (nil, bools, numbers,
# fixext: type byte and data); a length field of 1, 2 or 4 bytes and that many bytes (bin, str; ext: one more, its
# type); or a count field of 2 or 4 bytes and that many objects (arrays) or pairs of them (maps).
_FIXED = {0xC0: 0, 0xC2: 0, 0xC3: 0, 0xCA: 4, 0xCB: 8, 0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8, 0xD0: 1, 0xD1: 2,
          0xD2: 4, 0xD3: 8, 0xD4: 2, 0xD5: 3, 0xD6: 5, 0xD7: 9, 0xD8: 17}  # fmt: skip
_SIZED = {0xC4: (1, 0), 0xC5: (2, 0), 0xC6: (4, 0), 0xC7: (1, 1), 0xC8: (2, 1), 0xC9: (4, 1), 0xD9: (1, 0),
          0xDA: (2, 0), 0xDB: (4, 0)}  # fmt: skip  # (length field bytes, type bytes)
_COUNTED = {0xDC: (2, 1), 0xDD: (4, 1), 0xDE: (2, 2), 0xDF: (4, 2)}  # (count field bytes, objects an entry)


def scan(data: bytes, max_objects: int = MAX_OBJECTS, max_depth: int = MAX_DEPTH) -> None:
    """Walks the msgpack bytes without building anything and refuses more than ``max_objects`` objects or nesting
    deeper than ``max_depth``. It stops at the first object over the limit, so its cost is bounded by the limit,
    not the message (bin and str payloads are skipped by their length). Malformed bytes are left to msgpack."""
    n, pos, end = 0, 0, len(data)
    todo = [1]  # objects still to read at each open level (the message itself: one)
    while todo:
        if todo[-1] == 0:
            todo.pop()
            continue
        if pos >= end:
            return  # truncated: msgpack names it
        todo[-1] -= 1
        n += 1
        if n > max_objects:
            raise ProtocolError(
                f"the message holds more than {max_objects} msgpack objects (send arrays as numpy arrays, "
                "not nested lists)"
            )
        b = data[pos]
        pos += 1
        if b < 0x80 or b >= 0xE0:  # positive and negative fixint
            continue
        if 0xA0 <= b < 0xC0:  # fixstr
            pos += b & 0x1F
            continue
        if b < 0xA0:  # fixmap, fixarray
            count = (b & 0x0F) * (2 if b < 0x90 else 1)
        elif b in _FIXED:
            pos += _FIXED[b]
            continue
        elif b in _SIZED:
            width, extra = _SIZED[b]
            pos += width + extra + int.from_bytes(data[pos : pos + width], "big")
            continue
        elif b in _COUNTED:
            width, per = _COUNTED[b]
            count = per * int.from_bytes(data[pos : pos + width], "big")
            pos += width
        else:
            return  # 0xc1, never used: msgpack names it
        if count:
            if len(todo) > max_depth:
                raise ProtocolError(f"the message nests deeper than {max_depth} levels")
            todo.append(count)


SERVER_FIELDS = ("server", "protocol", "action_dim", "action_horizon", "obs_horizon", "state_dims", "uses_images",
                 "reasons", "keys", "dialogue")  # fmt: skip
"""The metadata's fields beside the policy's spec: the server's own, and what follows from the spec."""
