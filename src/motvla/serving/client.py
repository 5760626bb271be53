"""``RemotePolicy``: a served policy (``motvla serve``, or any openpi websocket policy server) behind the interface
of :class:`motvla.inference.policy.Policy` (``reset`` / ``needs_image`` / ``act`` / ``dialogue``), so that
:func:`motvla.sim.rollout.rollout` and ``motvla evaluate ws://HOST:PORT`` play it exactly as a local one."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from motvla.core.errors import ConfigError, MotvlaError
from motvla.serving.protocol import SERVER_FIELDS, ProtocolError, check_token, packb, unpackb

TOKEN_ENV = "MOTVLA_SERVE_TOKEN"
"""The shared token, read from the environment where none is passed (keeps it off command lines)."""


class ServerError(MotvlaError, RuntimeError, ValueError):
    """The server refused a request or failed on it (its message), or could not be reached or trusted.

    A RuntimeError, as openpi's client raises a server's error, and a ValueError, the family the ``motvla`` command
    line prints as one line: what it names (a wrong address or token, a server that refused a request and said why,
    a reply that is not an action) is the user's to fix, and a client-side traceback would add nothing to it."""


class ServerUnreachable(ServerError, ConnectionError):
    """No policy server answers at the address (nothing listening, not a policy server, full, or gone)."""


class TokenRefused(ServerError, PermissionError):
    """The policy server refused the token (HTTP 401)."""


class RemotePolicy:
    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0) -> None:
        """Connects to ``url`` (``ws://host:port``) and reads the server's metadata; ``token``: the server's shared
        token (default ``$MOTVLA_SERVE_TOKEN``)."""
        from websockets.sync.client import connect

        if not url.startswith(("ws://", "wss://")):
            raise ConfigError(f"a policy server's address is ws://HOST:PORT (or wss://), got {url!r}")
        self.url = url
        token = token if token is not None else os.environ.get(TOKEN_ENV) or None
        check_token(token)
        self._token = token
        headers = {"Authorization": f"Api-Key {token}"} if token else None
        try:
            # legacy=True: a connection held by this object, not a with-block (websockets >= 17.1)
            self._ws = connect(url, additional_headers=headers, max_size=None, compression=None,
                               open_timeout=timeout, legacy=True)  # fmt: skip
        except Exception as e:
            status = getattr(getattr(e, "response", None), "status_code", None)
            if status == 401:
                raise TokenRefused(
                    f"the policy server at {url} refused the token: pass the server's --token to --token "
                    f"(or set ${TOKEN_ENV})"
                ) from e
            if status == 503:
                body = (getattr(e.response, "body", b"") or b"HTTP 503").decode(errors="replace").strip()
                raise ServerUnreachable(
                    f"the policy server at {url} is full ({body}); or start it with a larger --max_connections"
                ) from e
            raise ServerUnreachable(
                f"no policy server at {url} ({type(e).__name__}: {e}); start one with `motvla serve --checkpoint ...`"
                " or check the host and port"
            ) from e
        self._timeout = timeout
        try:
            meta = self._receive("its metadata")
        except ServerError:
            self._ws.close()
            raise
        if not isinstance(meta, dict):  # openpi's servers send their own keys: only the form is checked
            self._ws.close()
            raise ServerUnreachable(
                f"the server at {url} is not a policy server (its first message is not the protocol's metadata); "
                "check the host and port"
            )
        self.metadata: dict[str, Any] = meta
        self.spec = self._spec(meta)
        """The served policy's :class:`~motvla.inference.spec.PolicySpec`, rebuilt from the metadata; None for a
        server that is not motvla's (openpi's send no spec: the rollout's arguments decide)."""
        self.reasoning: str | None = None
        self.choices: list = []  # a served policy's target-token weights do not cross the protocol
        self.last_reply: dict[str, Any] = {}
        self._needs_image = True

    def _spec(self, meta: dict[str, Any]):
        if "action_expert" not in meta:
            return None
        from motvla.inference.spec import PolicySpec

        try:
            return PolicySpec.from_dict({k: v for k, v in meta.items() if k not in SERVER_FIELDS},
                                        f"the metadata of the policy server at {self.url}")  # fmt: skip
        except ValueError as e:
            self._ws.close()
            raise ServerError(
                f"{e} (the server sent a policy spec this motvla cannot read: update one of them)"
            ) from e

    def __getstate__(self):  # a worker process of a parallel evaluation connects on its own
        return {"url": self.url, "token": self._token, "timeout": self._timeout}

    def __setstate__(self, state):
        self.__init__(state["url"], state["token"], state["timeout"])

    def _receive(self, what: str) -> Any:
        from websockets.exceptions import ConnectionClosed

        try:
            reply = self._ws.recv(timeout=self._timeout)
        except ConnectionClosed as e:
            why = f"code {e.rcvd.code}: {e.rcvd.reason}" if e.rcvd is not None else "no close frame"
            raise ServerUnreachable(
                f"the policy server at {self.url} closed the connection before sending {what} ({why}); "
                "see the server's log, and start it again if it stopped"
            ) from e
        except TimeoutError as e:
            raise ServerUnreachable(
                f"the policy server at {self.url} sent no {what} within {self._timeout:g} s; it may be busy "
                "(another client's dialogue) or stuck: pass a larger timeout or see the server's log"
            ) from e
        if isinstance(reply, str):
            raise ServerError(reply)
        try:
            return unpackb(reply)
        except ProtocolError as e:
            raise ServerError(
                f"the policy server at {self.url} sent {what} that is not the protocol's: {e}"
            ) from e

    def _call(self, req: dict[str, Any]) -> dict[str, Any]:
        from websockets.exceptions import ConnectionClosed

        try:
            self._ws.send(packb(req))
        except ConnectionClosed as e:
            raise ServerUnreachable(
                f"the policy server at {self.url} closed the connection; see the server's log, and start it again "
                "if it stopped"
            ) from e
        reply = self._receive("a reply")
        if not isinstance(reply, dict):
            raise ServerError(
                f"the policy server at {self.url} replied with a {type(reply).__name__}, not a map"
            )
        return reply

    def reset(self, task_prompt: str | None = None, seed: int | None = None, task: str | None = None) -> None:
        """Starts an episode on the server: ``task_prompt`` (a multitask policy's prompt also picks its task) or
        ``task`` (a task's name) as :meth:`motvla.inference.policy.Policy.reset` takes them."""
        r = self._call({"type": "reset", **({"prompt": task_prompt} if task_prompt else {}),
                        **({"seed": int(seed)} if seed is not None else {}),
                        **({"task": task} if task else {})})  # fmt: skip
        self.task_prompt = r["prompt"]
        self.task = r.get("task")  # the task the server's policy acts for (a server before tasks: None)
        self._needs_image = bool(r["needs_image"])
        self.reasoning = None

    def needs_image(self) -> bool:
        return self._needs_image

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        keys = self.spec.state_keys if self.spec is not None else self.metadata.get("state_keys", ["state"])
        req = {k: np.asarray(obs[k]) for k in (*keys, "rgb") if obs.get(k) is not None}
        r = self._call(req)
        actions = r.get("actions")
        d = self.metadata.get("action_dim")  # an openpi server need not say
        if self.spec is not None and self.spec.tasks and getattr(self, "task", None):
            d = self.spec.task(self.task).action_dim  # a multitask policy answers in its task's dimensions
        if (
            not isinstance(actions, np.ndarray)
            or actions.dtype.kind not in "fiu"
            or actions.ndim != 2
            or actions.shape[0] < 1
            or (isinstance(d, int) and actions.shape[1] != d)
        ):
            got = (
                f"{list(actions.shape)} {actions.dtype}"
                if isinstance(actions, np.ndarray)
                else type(actions).__name__
            )
            raise ServerError(
                f"the policy server at {self.url} replied without an (n, {d or 'action_dim'}) numeric 'actions' "
                f"array (got {got}): it is not this protocol's policy server, or a different version"
            )
        if not np.all(np.isfinite(actions)):
            raise ServerError(  # never executed: a NaN action sent to a robot is undefined motion
                f"the policy server at {self.url} replied with a non-finite action (NaN or inf) at step "
                f"{r.get('t')}: its policy is broken (NaN weights or statistics); the action was not used"
            )
        self.last_reply = r
        self._needs_image = bool(r.get("needs_image", True))
        self.reasoning = r.get("reasoning")
        return np.asarray(actions[0], np.float32)

    def dialogue(self, prompt, image=None, max_new_tokens: int = 64) -> str:
        req: dict[str, Any] = {"type": "dialogue", "prompt": prompt, "max_new_tokens": max_new_tokens}
        if image is not None:
            req["image"] = np.asarray(image, np.uint8)
        return self._call(req)["text"]

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> RemotePolicy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
