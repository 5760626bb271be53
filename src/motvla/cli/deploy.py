"""The deployment commands: ``motvla serve`` (a trained policy over openpi's websocket protocol), ``motvla chat``
(dialogue mode, streamed), ``motvla act`` (one action chunk from a frame and a state, no simulator) and ``motvla
bench`` (the paper's latency protocol).

Each raises ``ValueError`` / ``FileNotFoundError`` with the fix for a mistake a user can make; the CLI prints it on
one line (:mod:`motvla.cli`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from motvla.cli.chat import Chat, chat  # noqa: F401 - where `motvla chat` was (motvla.deploy_commands)
from motvla.cli.commands import Preset, read_image
from motvla.core.errors import ConfigError, DataError, MissingPathError
from motvla.core.names import DType


def serve(
    checkpoint: str,
    host: str = "127.0.0.1",
    port: int = 8000,
    token: str | None = None,
    keys: dict[str, str] | None = None,
    max_message_mb: float = 16.0,
    max_connections: int = 16,
    max_queue: int = 1,
    backbone_ckpt: str | None = None,
    n_action_steps: int | None = None,
    reason_every: int | None = None,
    sampler: str | None = None,
    num_inference_steps: int | None = None,
    seed: int = 0,
    device: str = "auto",
    dtype: DType = "auto",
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
        max_connections: connections served at once; another is refused with HTTP 503 (16: one per robot,
            simulator or evaluate worker of a 16-core machine; the model answers one request at a time).
        max_queue: frames a connection may have waiting before the server stops reading from it (1: a client of
            this protocol waits for each reply). A connection buffers at most about (max_queue + 3) messages.
        backbone_ckpt: the stage-1 checkpoint (default: the one the policy records).
        n_action_steps: actions executed per denoised chunk (default: the checkpoint's).
        reason_every: environment steps between fast-reasoning calls (default: the checkpoint's, else once per
            chunk).
        sampler: the denoising sampler, ddim or ddpm (default: the checkpoint's).
        num_inference_steps: denoising steps per action chunk (default: the checkpoint's).
        seed: the sampling seed of every episode that is not reset with its own.
        device: where the model acts: auto (this process's GPU, else the CPU), cpu, cuda, cuda:N.
        dtype: what it computes in: auto (bf16 where the device has it natively, else fp32), fp32, bf16, fp16.
    """
    import asyncio

    from motvla.inference.policy import Policy
    from motvla.serving.client import TOKEN_ENV
    from motvla.serving.protocol import check_token
    from motvla.serving.server import PolicyServer

    if not 0 <= port < 65536:
        raise ConfigError(f"--port must be in [0, 65535], got {port}")
    if max_message_mb <= 0:
        raise ConfigError(f"--max_message_mb must be > 0, got {max_message_mb}")
    token = token if token is not None else os.environ.get(TOKEN_ENV) or None
    check_token(token)  # before the checkpoint loads: a token no client can send is refused at once
    policy = Policy.from_checkpoint(checkpoint, backbone_ckpt=backbone_ckpt, n_action_steps=n_action_steps,
                                    reason_every=reason_every, sampler=sampler,
                                    num_inference_steps=num_inference_steps, seed=seed, device=device,
                                    dtype=dtype)  # fmt: skip
    server = PolicyServer(policy, host=host, port=port, token=token, keys=dict(keys or {}),
                          max_message_bytes=int(max_message_mb * (1 << 20)), max_connections=max_connections,
                          max_queue=max_queue)  # fmt: skip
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
        raise DataError(f"cannot listen on {host}:{port} ({e}); pick another --port (0: any free one)") from e
    print("[motvla serve] stopped", flush=True)


# ---------------------------------------------------------------------- act: one action chunk, no simulator


def act(
    checkpoint: str,
    image: str | None = None,
    state: str | None = None,
    prompt: str | None = None,
    obs: dict[str, str] | None = None,
    steps: int = 1,
    resize: bool = False,
    seed: int = 0,
    json: bool = False,
    device: str = "auto",
    dtype: DType = "auto",
) -> dict:
    """The fast-reasoning text and the action chunk of a stage-2 checkpoint for one observation: a check of a
    checkpoint without a simulator.

    Args:
        checkpoint: a stage-2 checkpoint or a ``motvla export`` policy directory.
        image: the camera frame (a PNG of the demo camera's view, at the policy's image size).
        state: the robot state, comma-separated (``--state=-0.1,0.2,...`` when the first value is negative) or a
            .npy file.
        prompt: the task prompt (default: the policy's canonical one).
        obs: the policy's other state keys, each a .npy file or comma-separated, e.g. ``'{privileged: p.npy}'``.
        steps: feed the same observation this many times (fills the H_I window as a still scene would).
        resize: resize the image to the policy's size (otherwise another size is refused).
        seed: the sampling seed.
        json: print one JSON object instead of the table.
        device: where the model acts: auto (this process's GPU, else the CPU), cpu, cuda, cuda:N.
        dtype: what it computes in: auto (bf16 where the device has it natively, else fp32), fp32, bf16, fp16.
    """
    import json as json_module

    from motvla.inference.policy import Policy

    if steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {steps}")
    policy = Policy.from_checkpoint(checkpoint, seed=seed, device=device, dtype=dtype)
    observation: dict[str, Any] = {}
    given = {"state": state, **(obs or {})}
    unknown = sorted(set(given) - set(policy.spec.state_keys))
    if unknown:
        raise ConfigError(f"this policy reads {policy.spec.state_keys}; it has no {unknown}")
    for k in policy.spec.state_keys:
        if given.get(k) is None:
            flag = "--state" if k == "state" else f"--obs '{{{k}: FILE.npy}}'"
            raise ConfigError(f"this policy reads {k!r} ({policy.state_norm[k].dim} values): pass {flag}")
        observation[k] = _vector(given[k], k)
    if image:
        observation["rgb"] = read_image(image, policy.spec.image_size if resize else None)
    elif policy.needs_image():
        raise ConfigError(
            f"this policy needs a camera frame ({policy.spec.image_size} px): pass --image FRAME.png"
        )
    policy.reset(task_prompt=prompt, seed=seed)
    try:
        for _ in range(steps):
            action = policy.act(observation)
    except ValueError as e:
        raise ConfigError(f"{e} (from --image / --state / --obs)") from e
    out = {"checkpoint": checkpoint, "prompt": policy.task_prompt, "reasoning": policy.reasoning,
           "action": action.tolist(), "chunk": policy.last_chunk.tolist(),
           "n_action_steps": policy.spec.n_action_steps, "control_mode": policy.spec.control_mode,
           "device": str(policy.device), "dtype": str(policy.dtype).removeprefix("torch.")}  # fmt: skip
    if json:
        print(json_module.dumps(out))
        return out
    print(f"policy:    {out['checkpoint']} on {out['device']} in {out['dtype']}")
    print(f"prompt:    {out['prompt']}")
    print(
        f"reasoning: {out['reasoning'] if out['reasoning'] is not None else '(none: this policy does not reason)'}"
    )
    print(f"chunk ({len(out['chunk'])} x {len(out['action'])}, {policy.spec.control_mode}; the first "
          f"{policy.spec.n_action_steps} are executed):")  # fmt: skip
    for i, a in enumerate(out["chunk"]):
        print(f"  {i:2d} " + " ".join(f"{v:+.4f}" for v in a))
    return out


def _vector(value: str, name: str) -> np.ndarray:
    """``--state`` / an ``--obs`` value (comma-separated numbers or a .npy file) as float32, refused by name if it
    holds NaN / inf after the cast (``nan`` parses as a float; a float64 1e300 becomes inf in float32)."""
    from motvla.inference.policy import check_finite

    flag = "--state" if name == "state" else f"--obs {name}"
    if str(value).endswith(".npy"):
        if not Path(value).is_file():
            raise MissingPathError(f"no file at {value} ({flag})")
        try:
            raw = np.load(value, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise DataError(f"{value} ({flag}) is not a .npy array numpy reads without pickle ({e})") from e
        if raw.dtype.kind not in "biuf":
            raise DataError(f"{value} ({flag}) holds {raw.dtype} values, not numbers")
        with np.errstate(over="ignore", invalid="ignore"):
            x = raw.astype(np.float32).reshape(-1)
    else:
        try:
            with np.errstate(over="ignore", invalid="ignore"):
                x = np.asarray([float(v) for v in str(value).split(",")], np.float32)
        except ValueError as e:
            raise ConfigError(
                f"{name} must be comma-separated numbers or a .npy file, got {value[:60]!r}"
            ) from e
    return check_finite(x, flag, "pass finite numbers (within float32's range, 3.4e38).")


# ---------------------------------------------------------------------- bench: the paper's latency protocol


def bench(
    checkpoint: str | None = None,
    preset: Preset = "small",
    device: str = "cpu",
    dtype: str = "bf16",
    iters: int = 50,
    warmup: int = 5,
    max_new_tokens: int = 16,
    prompt_tokens: int = 32,
    schedulers: list[str] | None = None,
    compile: bool = False,
    threads: int = 0,
    out: str | None = None,
    force: bool = False,
) -> dict:
    """Latency of a checkpoint or a preset by the paper's protocol: prefill, fast reasoning, slow reasoning of 16
    tokens, denoising per scheduler and step count, one plan, the action rate; p50 / p90 / p99 after warm-up.

    Args:
        checkpoint: a stage-2 checkpoint or exported policy (default: a random ``preset`` with the shipped action
            expert: the architecture's cost).
        preset: the random-init preset when no checkpoint is given (small, 0.5b, 7b, debug).
        device: cpu or cuda (timings synchronised).
        dtype: bf16 (the paper's) or fp32 (weights cast).
        iters: timed iterations (the paper: 50).
        warmup: untimed iterations first.
        max_new_tokens: slow reasoning's length (the paper: 16; EOS ignored).
        prompt_tokens: the task prompt's text length in tokens (at most the model's context, less the image's
            tokens and max_new_tokens).
        schedulers: denoising runs as ``sampler:steps`` (default ``[ddim:10, ddpm:100]``).
        compile: torch.compile the action expert.
        threads: CPU threads (0: torch's default).
        out: write the record as JSON here.
        force: build a preset even where there is too little memory for it (otherwise refused, with the numbers:
            a preset is built in fp32, 4 bytes a parameter, e.g. about 54 GiB for 7b).
    """
    import json

    from motvla.core.files import write_json_atomic
    from motvla.inference.bench import format_record, run

    record = run(checkpoint, preset, device, dtype, iters, warmup, max_new_tokens, prompt_tokens, schedulers,
                 compile, threads, force)  # fmt: skip
    print(format_record(record))
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out, record, indent=2)
        print(f"[motvla bench] record -> {out}")
    else:
        print(json.dumps({"action_hz": record["action_hz"], **({"fast_hz": record["timings"]["fast"]["hz"]}
                                                               if "fast" in record["timings"] else {})}))  # fmt: skip
    return record
