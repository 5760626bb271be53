"""``RemotePolicy``: a served policy (``motvla serve``, or any openpi websocket policy server) behind the interface
of :class:`motvla.policy.Policy` (``reset`` / ``needs_image`` / ``act`` / ``dialogue``), so that
:func:`motvla.sim.rollout.rollout` and ``motvla evaluate ws://HOST:PORT`` play it exactly as a local one."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from motvla.serving.protocol import packb, unpackb

TOKEN_ENV = "MOTVLA_SERVE_TOKEN"
"""The shared token, read from the environment where none is passed (keeps it off command lines)."""


class ServerError(RuntimeError):
    """The server refused a request or failed on it (its message)."""


class RemotePolicy:
    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0) -> None:
        """Connects to ``url`` (``ws://host:port``) and reads the server's metadata; ``token``: the server's shared
        token (default ``$MOTVLA_SERVE_TOKEN``)."""
        from websockets.sync.client import connect

        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"a policy server's address is ws://HOST:PORT (or wss://), got {url!r}")
        self.url = url
        token = token if token is not None else os.environ.get(TOKEN_ENV)
        self._token = token
        headers = {"Authorization": f"Api-Key {token}"} if token else None
        try:
            # legacy=True: a connection held by this object, not a with-block (websockets >= 17.1)
            self._ws = connect(url, additional_headers=headers, max_size=None, compression=None,
                               open_timeout=timeout, legacy=True)  # fmt: skip
        except Exception as e:
            status = getattr(getattr(e, "response", None), "status_code", None)
            if status == 401:
                raise PermissionError(
                    f"the policy server at {url} refused the token: pass --token (or set ${TOKEN_ENV})"
                ) from e
            raise ConnectionError(
                f"no policy server at {url} ({type(e).__name__}: {e}); start one with `motvla serve --checkpoint ...`"
            ) from e
        self._timeout = timeout
        self.metadata: dict[str, Any] = unpackb(self._ws.recv(timeout=timeout))
        m = self.metadata
        for k in ("env_id", "control_mode", "image_size", "scene", "extra_layout"):
            setattr(self, k, m.get(k))
        self.camera = m.get("camera", "unrecorded")
        self.state_keys = list(m.get("state_keys", ["state"]))
        self.task_prompts = list(m.get("task_prompts") or [])
        self.reasoning: str | None = None
        self.last_reply: dict[str, Any] = {}
        self._needs_image = True

    def __getstate__(self):  # a worker process of a parallel evaluation connects on its own
        return {"url": self.url, "token": self._token, "timeout": self._timeout}

    def __setstate__(self, state):
        self.__init__(state["url"], state["token"], state["timeout"])

    def _call(self, req: dict[str, Any]) -> dict[str, Any]:
        self._ws.send(packb(req))
        reply = self._ws.recv(timeout=self._timeout)
        if isinstance(reply, str):
            raise ServerError(reply)
        return unpackb(reply)

    def reset(self, task_prompt: str | None = None, seed: int | None = None) -> None:
        r = self._call({"type": "reset", **({"prompt": task_prompt} if task_prompt else {}),
                        **({"seed": int(seed)} if seed is not None else {})})  # fmt: skip
        self.task_prompt = r["prompt"]
        self._needs_image = bool(r["needs_image"])
        self.reasoning = None

    def needs_image(self) -> bool:
        return self._needs_image

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        req = {k: np.asarray(obs[k]) for k in (*self.state_keys, "rgb") if obs.get(k) is not None}
        r = self._call(req)
        self.last_reply = r
        self._needs_image = bool(r["needs_image"])
        self.reasoning = r.get("reasoning")
        return np.asarray(r["actions"][0], np.float32)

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
