"""The deployment commands: ``motvla serve`` (a trained policy over openpi's websocket protocol).

Each raises ``ValueError`` / ``FileNotFoundError`` with the fix for a mistake a user can make; the CLI prints it on
one line (:mod:`motvla.cli`).
"""

from __future__ import annotations

import os


def serve(
    checkpoint: str,
    host: str = "127.0.0.1",
    port: int = 8000,
    token: str | None = None,
    keys: dict[str, str] | None = None,
    max_message_mb: float = 16.0,
    backbone_ckpt: str | None = None,
    n_action_steps: int | None = None,
    reason_every: int | None = None,
    sampler: str | None = None,
    num_inference_steps: int | None = None,
    seed: int = 0,
) -> None:
    """Serves a stage-2 policy over openpi's websocket policy protocol (openpi-client's WebsocketClientPolicy works).

    Each connection gets its own episode state; requests are observations (``state``, the policy's other state keys,
    ``rgb``, ``prompt``), ``{"type": "reset"}`` and ``{"type": "dialogue"}`` (:mod:`motvla.serving.server`). Stops
    cleanly on SIGTERM or Ctrl-C. Evaluate it with ``motvla evaluate ws://HOST:PORT``.

    Args:
        checkpoint: a stage-2 checkpoint (runs/ae_dp*/checkpoints/last.ckpt or a sharded directory) or a
            ``motvla export`` directory.
        host: the address to bind: 127.0.0.1 (this machine only) unless told; 0.0.0.0 for every interface (then
            set a token).
        port: the port (0: any free one, printed).
        token: a shared token the clients must send (``Authorization: Api-Key <token>``, openpi-client's
            ``api_key``); default ``$MOTVLA_SERVE_TOKEN``; none: no authentication.
        keys: observation key mapping ``{their name: ours}``, e.g. LeRobot's
            ``'{observation.state: state, observation.images.base: rgb}'``.
        max_message_mb: the largest message accepted; a larger one closes that connection (websocket 1009).
        backbone_ckpt: the stage-1 checkpoint (default: the one the policy records).
        n_action_steps, reason_every, sampler, num_inference_steps: as in ``motvla evaluate`` (default: the
            checkpoint's).
        seed: the sampling seed of every episode that is not reset with its own.
    """
    import asyncio

    from motvla.policy import Policy
    from motvla.serving.client import TOKEN_ENV
    from motvla.serving.server import PolicyServer

    if not 0 <= port < 65536:
        raise ValueError(f"--port must be in [0, 65535], got {port}")
    if max_message_mb <= 0:
        raise ValueError(f"--max_message_mb must be > 0, got {max_message_mb}")
    token = token if token is not None else os.environ.get(TOKEN_ENV) or None
    policy = Policy.from_checkpoint(checkpoint, backbone_ckpt=backbone_ckpt, n_action_steps=n_action_steps,
                                    reason_every=reason_every, sampler=sampler,
                                    num_inference_steps=num_inference_steps, seed=seed)  # fmt: skip
    server = PolicyServer(policy, host=host, port=port, token=token, keys=dict(keys or {}),
                          max_message_bytes=int(max_message_mb * (1 << 20)))  # fmt: skip
    if host not in ("127.0.0.1", "localhost", "::1") and token is None:
        print(f"[motvla serve] warning: serving on {host} with no token: anyone who can reach it can drive the robot; "
              f"set --token or ${TOKEN_ENV}", flush=True)  # fmt: skip

    async def main():
        import threading

        ready = threading.Event()
        task = asyncio.create_task(server.serve_forever(ready))
        while not ready.is_set() and not task.done():
            await asyncio.sleep(0.05)
        if not task.done():
            m = server.metadata()
            print(f"[motvla serve] {checkpoint} on {server.url} ({m['env_id']}, {m['control_mode']}, actions "
                  f"{m['action_horizon']} x {m['action_dim']}, state keys {m['state_keys']}, images "
                  f"{'yes' if m['uses_images'] else 'no'}, token {'required' if token else 'none'}); "
                  "GET /healthz; Ctrl-C or SIGTERM stops", flush=True)  # fmt: skip
        await task

    try:
        asyncio.run(main())
    except OSError as e:
        raise ValueError(
            f"cannot listen on {host}:{port} ({e}); pick another --port (0: any free one)"
        ) from e
    print("[motvla serve] stopped", flush=True)
