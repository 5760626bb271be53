"""``motvla serve``: a stage-2 policy behind openpi's websocket policy protocol (:mod:`motvla.serving.protocol`).

One connection is one robot (or simulator): it gets its own episode state (the observation windows, the action
queue, the sampling generator), and the model itself is shared. Requests are msgpack dicts:

- an **observation** (openpi's ``infer``): ``state`` (and the policy's other state keys, e.g. ``privileged`` or
  ``extra``: the metadata's ``state_keys``), ``rgb`` ((H, W, 3) or (3, H, W) uint8, the demo camera's view; needed on
  the steps the metadata's reply field ``needs_image`` says), optionally ``prompt`` (a prompt other than the
  episode's starts a new episode with it). Other names are mapped with ``keys`` (LeRobot's ``observation.state`` ->
  ``state``, ``observation.images.<camera>`` -> ``rgb``). The reply: ``actions`` (n, D_a) in the environment's units,
  the actions of the current chunk from this step on (``actions[0]`` is this step's; the local
  :class:`~motvla.inference.policy.Policy` returns the same action for the same observations and seed), ``chunk`` (H_A, D_a),
  the whole denoised chunk when one was planned at this step, ``planned``, ``needs_image`` (for the next step),
  ``reasoning`` (the fast-reasoning text), ``t`` and ``server_timing`` (``infer_ms``, ``queue_ms``).

  MoTVLA's action expert reads the last H_I observations: send every step's observation (our
  :class:`~motvla.serving.client.RemotePolicy` does). A client that executes a whole chunk between requests (openpi's
  ``ActionChunkBroker``) gets windows of frames that far apart.
- ``{"type": "reset", "prompt": ..., "seed": ...}``: a new episode (both optional: the canonical prompt, seed 0).
- ``{"type": "dialogue", "prompt": ..., "image": ..., "max_new_tokens": ...}``: slow reasoning (the generalist's
  dialogue mode) on the same connection; ``prompt`` may be a conversation (a list of ``{"role", "content"}``).
- ``{"type": "metadata"}``: the metadata again.

A malformed request, a wrong shape or dtype, or an unknown key gets a text-frame error naming it, and the connection
goes on; so does a request the policy fails on (a non-finite action is such a failure: it is never sent). The server
binds 127.0.0.1 unless told otherwise; with a token, a connection without it (openpi's ``Authorization: Api-Key
<token>`` header, or ``Bearer <token>``; a missing, repeated or malformed header alike) is refused with HTTP 401
before any model work; ``GET /healthz`` answers 200. SIGTERM (and Ctrl-C) closes the connections and stops.

One client cannot starve the others. One worker thread decodes and answers the requests in the order they arrive,
never the event loop, and a message's msgpack objects and nesting are bounded before anything is built
(:func:`motvla.serving.protocol.scan`), so no message costs the worker more than about 1.5 ms beyond its bytes. What
a connection buffers is bounded: a message over ``max_message_bytes`` closes that connection (websocket code 1009),
and reading from a connection pauses once more than ``max_queue`` of its frames wait, so a connection holds about
``max_queue + 3`` messages at most (the waiting frames, the one being read, the request in hand and its decoded
copy; tests/test_serve_hardening.py measures it). Beyond ``max_connections`` a new connection is refused with HTTP
503. Together: at most about ``max_connections * (max_queue + 3) * max_message_bytes`` (16 * 4 * 16 MiB = 1 GiB by
default; a real request is one frame and a few arrays, under 1 MiB at 224 px).
"""

from __future__ import annotations

import asyncio
import hmac
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from motvla.core.errors import ConfigError, DivergedError
from motvla.serving.protocol import ProtocolError, check_token, packb, unpackb

DEFAULT_PORT = 8000
MAX_MESSAGE_BYTES = 16 << 20
"""16 MiB: a few hundred 224 px frames; a larger message closes the connection (1009)."""
MAX_CONNECTIONS = 16
"""16 connections: one per robot, simulator or ``motvla evaluate --workers`` process (one per core of a 16-core
machine). The model answers one request at a time, so more connections only wait longer for it, and each may hold
``(max_queue + 3) * max_message_bytes`` of buffers."""
MAX_QUEUE = 1
"""1 frame waiting per connection: a client of this protocol sends a request and waits for its reply (openpi's and
ours), so one waiting frame is all a well-behaved client fills. websockets' default (16) let a client that sends
without reading park about 20 messages on the server (the issue measured about 0.9 GiB a connection)."""
MAX_DIALOGUE_TOKENS = 512


class RequestError(ValueError):
    """A request the server refuses (its message goes back to the client)."""


@dataclass
class _Session:
    policy: Any  # this connection's Policy (its own episode state, the shared model)
    seed: int | None = None
    """The seed of the last reset (None: the policy's own); a prompt-started episode reuses it."""


@dataclass
class PolicyServer:
    """Serves a :class:`~motvla.inference.policy.Policy`. ``serve_forever`` runs it (asyncio); :class:`ServerThread` runs it in
    a thread (tests, notebooks)."""

    policy: Any
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    token: str | None = None
    max_message_bytes: int = MAX_MESSAGE_BYTES
    max_connections: int = MAX_CONNECTIONS
    max_queue: int = MAX_QUEUE
    keys: dict[str, str] = field(default_factory=dict)
    """Observation key mapping, ``{client's name: ours}`` (e.g. ``{"observation.state": "state"}``)."""
    name: str = "motvla"

    def __post_init__(self) -> None:
        bad = {k: v for k, v in self.keys.items() if v not in self._known()}
        if bad:
            raise ConfigError(
                f"keys maps to unknown observation keys {bad}; ours are {sorted(self._known())}"
            )
        check_token(self.token)
        for name in ("max_message_bytes", "max_connections", "max_queue"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
        self._token = None if self.token is None else self.token.encode("ascii")
        self._lock = threading.Lock()  # one model call at a time; each connection's state is its own
        self.connections = 0

    # ------------------------------------------------------------------ what the server says about itself

    def _known(self) -> set[str]:
        return {*self.policy.spec.state_keys, "rgb", "prompt"}

    def metadata(self) -> dict[str, Any]:
        """The policy's spec (:meth:`motvla.inference.spec.PolicySpec.to_dict`: what
        :class:`~motvla.serving.client.RemotePolicy` rebuilds it from) and the server's own fields
        (:data:`motvla.serving.protocol.SERVER_FIELDS`: what an openpi client reads without knowing motvla)."""
        p = self.policy
        c = p.spec.action_expert
        return {
            **p.spec.to_dict(),
            "server": self.name,
            "protocol": "openpi-websocket-msgpack",
            "action_dim": c.action_dim,
            "action_horizon": c.action_horizon,
            "obs_horizon": c.obs_horizon,
            "state_dims": p.spec.state_dims(),
            "uses_images": bool(c.use_images),
            "reasons": p.spec.reasons,
            "keys": dict(self.keys),
            "dialogue": p.backbone is not None,
        }

    # ------------------------------------------------------------------ requests (run in a worker thread)

    def _observation(self, req: dict[str, Any], policy=None) -> dict[str, Any]:
        policy = policy or self.policy  # the session's (a multitask policy's task is the session's)
        obs: dict[str, Any] = {}
        known = self._known()
        for k, v in req.items():
            ours = self.keys.get(k, k)
            if ours not in known:
                raise RequestError(
                    f"unknown observation key {k!r}; this policy reads {sorted(known)}"
                    + (f" (mapped: {self.keys})" if self.keys else " (map other names with --keys)")
                )
            if ours in obs:
                raise RequestError(f"the observation gives {ours!r} twice (under two names)")
            obs[ours] = v
        widths = {k: n.dim for k, n in policy.state_norm.items()}
        prompt = obs.get("prompt")
        if policy.spec.tasks and isinstance(prompt, str) and prompt != policy.task_prompt:
            try:  # the prompt switches the task: the state is that task's
                norm = policy.spec.task(prompt=prompt).normalization
            except ValueError as e:
                raise RequestError(str(e)) from e
            widths = {k: len(norm[k]["min"]) for k in policy.spec.state_keys}
        for k in policy.spec.state_keys:
            if k not in obs:
                continue
            v = obs[k]
            if not isinstance(v, np.ndarray | list | tuple | float | int) or isinstance(v, bool):
                raise RequestError(f"{k!r} must be a numeric array, got {type(v).__name__}")
            a = np.asarray(v)
            if a.dtype.kind not in "fiu":
                raise RequestError(f"{k!r} must be a numeric array, got dtype {a.dtype}")
            want = widths[k]
            if a.size != want:
                raise RequestError(f"{k!r} has {a.size} values ({list(a.shape)}), the policy's has {want}")
            if a.ndim != 1:
                raise RequestError(
                    f"{k!r} must be 1-D, shape ({want},), got {list(a.shape)}: one observation's state, not a "
                    "window or a batch"
                )
            if not np.all(np.isfinite(a)):
                raise RequestError(f"{k!r} holds NaN or inf")
            obs[k] = a.astype(np.float32).reshape(-1)
        if "rgb" in obs:
            obs["rgb"] = self._image(obs["rgb"], "rgb")
        if "prompt" in obs and not isinstance(obs["prompt"], str):
            raise RequestError(f"'prompt' must be a string, got {type(obs['prompt']).__name__}")
        return obs

    def _image(self, v: Any, name: str) -> np.ndarray:
        if not isinstance(v, np.ndarray):
            raise RequestError(f"{name!r} must be a uint8 image array, got {type(v).__name__}")
        if v.dtype != np.uint8:
            raise RequestError(f"{name!r} must be uint8 (0-255), got {v.dtype}")
        if v.ndim == 3 and v.shape[0] == 3 and v.shape[-1] != 3:
            v = v.transpose(1, 2, 0)  # (3, H, W) as LeRobot and torch keep images
        s = self.policy.spec.image_size
        if v.ndim != 3 or v.shape[-1] != 3 or (s and v.shape[:2] != (s, s)) or 0 in v.shape:
            want = f"({s}, {s}, 3) or (3, {s}, {s})" if s else "non-empty (H, W, 3) or (3, H, W)"
            raise RequestError(
                f"{name!r} must be a {want} uint8 image (the demos' camera), got {list(v.shape)}"
            )
        return np.ascontiguousarray(v)

    def handle(self, session: _Session, req: Any) -> dict[str, Any]:
        """One request -> its reply (raises :class:`RequestError` for a bad one)."""
        if not isinstance(req, dict) or not all(isinstance(k, str) for k in req):
            raise RequestError(f"a request is a msgpack map with string keys, got {type(req).__name__}")
        req = dict(req)
        kind = req.pop("type", "infer")
        if kind == "metadata":
            return self.metadata()
        if kind == "reset":
            return self._reset(session, req)
        if kind == "dialogue":
            return self._dialogue(session, req)
        if kind != "infer":
            raise RequestError(
                f"unknown request type {kind!r}: infer (the default), reset, dialogue or metadata"
            )
        p = session.policy
        obs = self._observation(req, p)
        prompt = obs.pop("prompt", None)
        if prompt is not None and prompt != p.task_prompt:  # a multitask policy: the prompt picks the task
            try:
                p.reset(task_prompt=prompt, seed=session.seed)
            except ValueError as e:
                raise RequestError(str(e)) from e
        missing = [k for k in p.spec.state_keys if k not in obs]
        if missing:
            raise RequestError(
                f"the observation has no {missing} (this policy reads {list(p.spec.state_keys)})"
            )
        if "rgb" not in obs and p.needs_image():
            raise RequestError(
                "this step needs 'rgb' (an image window or fast reasoning is due): see needs_image"
            )
        planned = not p.queue
        try:
            action = p.act(obs)
        except ValueError as e:
            raise RequestError(str(e)) from e
        actions = np.stack([action, *p.queue]).astype(np.float32)
        if not np.all(np.isfinite(actions)):  # never sent: a robot would execute it
            raise DivergedError(
                f"the policy produced a non-finite action (NaN or inf) at step {p.t}; its checkpoint's weights or "
                "statistics hold NaN or inf: retrain or export it again"
            )
        out = {
            "actions": actions,
            "planned": planned,
            "needs_image": bool(p.needs_image()),
            "reasoning": p.reasoning,
            "t": p.t,
        }
        if planned:
            out["chunk"] = p.last_chunk.astype(np.float32)
        return out

    def _reset(self, session: _Session, req: dict[str, Any]) -> dict[str, Any]:
        unknown = set(req) - {"prompt", "seed", "task"}
        if unknown:
            raise RequestError(f"a reset takes 'prompt', 'seed' and 'task', not {sorted(unknown)}")
        prompt, seed, task = req.get("prompt"), req.get("seed"), req.get("task")
        for key, value in (("prompt", prompt), ("task", task)):
            if value is not None and not isinstance(value, str):
                raise RequestError(f"'{key}' must be a string")
        if seed is not None and (
            not isinstance(seed, int | np.integer) or isinstance(seed, bool) or seed < 0
        ):
            raise RequestError(f"'seed' must be an integer >= 0, got {seed!r}")
        try:
            session.policy.reset(task_prompt=prompt, seed=None if seed is None else int(seed), task=task)
        except ValueError as e:
            raise RequestError(str(e)) from e
        session.seed = None if seed is None else int(seed)
        return {
            "ok": True,
            "prompt": session.policy.task_prompt,
            "task": session.policy.task.name,
            "needs_image": bool(session.policy.needs_image()),
        }

    def _dialogue(self, session: _Session, req: dict[str, Any]) -> dict[str, Any]:
        unknown = set(req) - {"prompt", "image", "max_new_tokens"}
        if unknown:
            raise RequestError(
                f"a dialogue request takes 'prompt', 'image' and 'max_new_tokens', not {sorted(unknown)}"
            )
        p = session.policy
        if p.backbone is None:
            raise RequestError("this policy has no stage-1 backbone (hde: none): it has no dialogue mode")
        prompt = req.get("prompt")
        if isinstance(prompt, list):
            if not all(isinstance(m, dict) and {"role", "content"} <= set(m) for m in prompt):
                raise RequestError("a conversation is a list of {'role': ..., 'content': ...} messages")
        elif not isinstance(prompt, str):
            raise RequestError("'prompt' must be a string or a conversation (a list of messages)")
        n = req.get("max_new_tokens", 64)
        if not isinstance(n, int) or not 1 <= n <= MAX_DIALOGUE_TOKENS:
            raise RequestError(
                f"'max_new_tokens' must be an integer in [1, {MAX_DIALOGUE_TOKENS}], got {n!r}"
            )
        image = req.get("image")
        if image is not None:
            if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
                raise RequestError("'image' must be an (H, W, 3) uint8 array")
            if image.ndim == 3 and image.shape[0] == 3 and image.shape[-1] != 3:
                image = image.transpose(1, 2, 0)  # (3, H, W)
            if image.ndim != 3 or image.shape[-1] != 3 or 0 in image.shape:
                raise RequestError(
                    f"'image' must be a non-empty (H, W, 3) or (3, H, W) uint8 image (RGB; resized to the "
                    f"backbone's {p.backbone.config.vision.image_size} px), got {list(image.shape)}"
                )
        try:
            text = p.dialogue(prompt, image=image, max_new_tokens=n)
        except ValueError as e:  # an over-long conversation, a bad message
            raise RequestError(str(e)) from e
        return {"text": text}

    # ------------------------------------------------------------------ the websocket side

    def _authorised(self, headers) -> bool:
        """Exactly one ``Authorization: Api-Key <token>`` (or ``Bearer``) header holding the token. Compared as
        bytes (websockets hands header values over decoded as ISO-8859-1, which encodes back to the bytes sent), so
        no header shape (missing, repeated, non-ASCII, another scheme) raises: each is simply not the token."""
        if self._token is None:
            return True
        values = headers.get_all("Authorization")
        if len(values) != 1:
            return False
        scheme, _, credential = values[0].strip().partition(" ")
        if scheme.lower() not in ("api-key", "bearer"):  # auth schemes are case-insensitive (RFC 9110)
            return False
        return hmac.compare_digest(credential.strip().encode("iso-8859-1", "replace"), self._token)

    def _process_request(self, connection, request):
        from http import HTTPStatus

        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if not self._authorised(request.headers):
            return connection.respond(
                HTTPStatus.UNAUTHORIZED,
                "a valid token is needed (one Authorization: Api-Key <token> header)\n",
            )
        if self.connections >= self.max_connections:
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE, self._full())
        return None

    def _full(self) -> str:
        return (
            f"the server is serving its {self.max_connections} connections (motvla serve --max_connections); "
            "try again when one closes\n"
        )

    async def _connection(self, ws) -> None:
        import websockets

        if self.connections >= self.max_connections:  # handshakes that passed _process_request together
            await ws.close(1013, self._full().strip()[:120])  # 1013: try again later
            return
        self.connections += 1
        try:
            session = _Session(self.policy.fork())
            await ws.send(packb(self.metadata()))
            async for message in ws:
                t0 = time.perf_counter()
                try:
                    if isinstance(message, str):
                        raise RequestError("a request is a binary msgpack frame, not text")
                    # decoded in the worker too: however costly a message is, the event loop goes on serving others
                    reply = await asyncio.get_running_loop().run_in_executor(
                        self._pool, self._request, session, message, t0
                    )
                    out = packb(reply)
                except (RequestError, ProtocolError) as e:
                    await ws.send(f"motvla serve: bad request: {e}")
                    continue
                except Exception as e:  # a model failure: named to the client, the server goes on
                    await ws.send(f"motvla serve: the policy failed on this request: {type(e).__name__}: {e}")
                    continue
                await ws.send(out)
        except websockets.exceptions.ConnectionClosed:
            pass  # the client went away (mid-request too): its session ends, the others go on
        finally:
            self.connections -= 1

    def _request(self, session: _Session, message: bytes, t0: float) -> dict[str, Any]:
        return self._locked(session, unpackb(message), t0)

    def _locked(self, session: _Session, req: Any, t0: float) -> dict[str, Any]:
        with self._lock:
            t1 = time.perf_counter()
            reply = self.handle(session, req)
            t2 = time.perf_counter()
        reply["server_timing"] = {"infer_ms": (t2 - t1) * 1e3, "queue_ms": (t1 - t0) * 1e3}
        return reply

    async def serve_forever(
        self, ready: threading.Event | None = None, stop: asyncio.Future | None = None
    ) -> None:
        """Serves until ``stop`` resolves (default: SIGTERM or SIGINT)."""
        import signal

        from websockets.asyncio.server import serve

        loop = asyncio.get_running_loop()
        if stop is None:
            stop = loop.create_future()
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, lambda: stop.done() or stop.set_result(None))
        # One worker decodes and answers every request, in the order they arrive: off the event loop, and never
        # beside a model call. Decoding beside one (a thread per connection) slowed the model calls of the
        # others 4-8x while one client sent costly messages: the threads share the GIL and the model's cores.
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="motvla-serve")
        try:
            async with serve(self._connection, self.host, self.port, max_size=self.max_message_bytes,
                             max_queue=self.max_queue, compression=None,
                             process_request=self._process_request) as server:  # fmt: skip
                self.port = server.sockets[0].getsockname()[1]  # port 0: the one the OS gave
                self._loop, self._stop = loop, stop
                if ready is not None:
                    ready.set()
                await stop
                server.close()
                await server.wait_closed()
        finally:
            self._pool.shutdown(wait=False, cancel_futures=True)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"


class ServerThread:
    """``with ServerThread(server) as url:`` serves in a background thread and stops on exit."""

    def __init__(self, server: PolicyServer) -> None:
        self.server = server
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        async def main():
            await self.server.serve_forever(self._ready, asyncio.get_running_loop().create_future())

        try:
            asyncio.run(main())
        except BaseException as e:
            self._error = e
            self._ready.set()

    def __enter__(self) -> str:
        self._thread.start()
        self._ready.wait(30)
        if self._error is not None:
            raise self._error
        return self.server.url

    def __exit__(self, *exc) -> None:
        s = self.server
        s._loop.call_soon_threadsafe(lambda: s._stop.done() or s._stop.set_result(None))
        self._thread.join(30)
