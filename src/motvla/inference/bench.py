"""``motvla bench``: the paper's latency protocol (appendix "Reasoning Latency") for a checkpoint or a preset.

The same image and prompt every iteration, warm-up first, then ``iters`` timed iterations (the paper: 50), bf16
where asked, GPU timings synchronised (``torch.cuda.synchronize`` around each), through the public API
(tokenisation and image preprocessing included):

- ``prefill``: the generalist over prompt + image tokens to the next-token logits;
- ``fast``: fast reasoning (one forward: the prefix K/V and the domain expert over the queries);
- ``slow``: slow reasoning of ``max_new_tokens`` tokens (the paper: 16; EOS ignored so every run decodes all);
- ``denoise <sampler> <steps>``: one action chunk from the action expert's condition, per scheduler and step count;
- ``act``: the policy's step as a robot sees it (:meth:`Policy.act` on a new observation each time, a chunk
  planned every ``n_action_steps``), whence the action rate in Hz; and ``plan``: one plan (reasoning + denoising).

Each figure is p50 / p90 / p99 / mean in ms with its Hz at p50; the record (JSON) holds the device, dtype, versions
and settings. The paper's reasoning frequencies (its Table: MoTVLA-14B 9 Hz and 1B 20 Hz on an H100, 4 and 11 Hz on
an A6000) are printed beside ours. ``benchmarks/reasoning_latency.py`` and ``benchmarks/policy_latency.py`` use the
same timers.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from motvla.core.errors import ConfigError

PAPER_REASONING_HZ = {"MoTVLA-14B": {"H100": 9, "A6000": 4}, "MoTVLA-1B": {"H100": 20, "A6000": 11}}
"""The paper's reasoning frequency (fast reasoning, bf16, 16-token limit, 50 iterations), its appendix table."""

DEFAULT_SCHEDULERS = ("ddim:10", "ddpm:100")


def time_fn(
    fn: Callable[[], Any], warmup: int, iters: int, sync: Callable[[], None] = lambda: None
) -> list[float]:
    """Seconds of each of ``iters`` calls of ``fn`` after ``warmup`` untimed ones, ``sync`` before and after each."""
    for _ in range(warmup):
        fn()
    sync()
    out = []
    for _ in range(iters):
        sync()
        t = time.perf_counter()
        fn()
        sync()
        out.append(time.perf_counter() - t)
    return out


def summary(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds) * 1e3
    p50 = float(np.percentile(ms, 50))
    return {"p50_ms": p50, "p90_ms": float(np.percentile(ms, 90)), "p99_ms": float(np.percentile(ms, 99)),
            "mean_ms": float(ms.mean()), "hz": 1e3 / p50 if p50 > 0 else float("inf"), "n": len(ms)}  # fmt: skip


PROMPT_WORDS = ("Your", "meta", "task", "is:", "stack", "the", "red", "cube", "on", "top", "of", "the", "green",
                "cube", "and", "then", "move", "the", "arm", "back")  # fmt: skip
"""The words :func:`prompt_with_tokens` cycles through."""


def prompt_with_tokens(model, n_text: int) -> str:
    """The longest task prompt of :data:`PROMPT_WORDS` (cycled) whose chat-templated text (image tokens excluded) is
    at most ``n_text`` tokens.

    Built in about linear time: the tokens of one cycle of the words are counted once, which gives the word count
    to expect (a byte-level BPE splits on the spaces before words, so the counts add up), and a few exact encodes
    correct it, stepping out by doubling and bisecting back where the counts did not add up: a handful of encodes
    of the prompt instead of one per word (which made ``--prompt_tokens 100000`` run for minutes, quadratic)."""

    def text(k: int) -> str:
        return " ".join(PROMPT_WORDS[i % len(PROMPT_WORDS)] for i in range(k))

    def count(k: int) -> int:
        return len(model.prompts.encode([{"role": "user", "content": text(k)}]).ids)

    cap = 10 * max(n_text, 0)  # the longest prompt tried (a word is at least a token: never reached)
    base, cycle = count(0), count(len(PROMPT_WORDS))
    if base > n_text:
        return ""
    per_word = max(cycle - base, 1) / len(PROMPT_WORDS)
    guess = min(cap, int((n_text - base) / per_word))
    # lo: a count known to fit; hi: one known not to (or cap + 1), found by doubling steps from the guess
    if count(guess) <= n_text:
        lo, step = guess, 1
        while lo + step <= cap and count(lo + step) <= n_text:
            lo, step = lo + step, step * 2
        hi = min(lo + step, cap + 1)
    else:
        hi, step = guess, 1
        while hi - step > 0 and count(hi - step) > n_text:
            hi, step = hi - step, step * 2
        lo = max(hi - step, 0)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if count(mid) <= n_text else (lo, mid)
    return text(lo)


def available_memory() -> int | None:
    """Bytes of memory a new allocation can still get here: ``MemAvailable`` of /proc/meminfo (the kernel's own
    estimate of what can be allocated without swapping), else psutil's figure of the same; None where neither is
    there (then nothing is checked)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        import psutil
    except ImportError:
        return None
    return int(psutil.virtual_memory().available)


def preset_bytes(preset: str) -> int:
    """The host memory a random ``preset`` build takes at its peak: its parameters and buffers counted on the meta
    device (no memory, about a second for the 7b preset), 4 bytes each, since :meth:`motvla.MoTVLA.from_preset`
    builds in fp32 and bench casts to bf16 (or moves to the GPU) only afterwards, one tensor at a time. The
    count is the one ``motvla plan`` makes of a preset (every parameter, the mirrored expert included)."""
    from motvla import MoTVLA

    with torch.device("meta"):
        model = MoTVLA.from_preset(preset)
    return 4 * (sum(p.numel() for p in model.parameters()) + sum(b.numel() for b in model.buffers()))


def check_memory(need: int, what: str, force: bool = False) -> None:
    """Refuses (ValueError, with both numbers) to build something of ``need`` bytes where less is available, unless
    ``force``: past it the kernel kills the process with no message (``bench --preset 7b`` on a 24 GB machine)."""
    have = available_memory()
    if have is None or need <= have:
        return
    gib = 1 << 30
    msg = (f"{what} needs about {need / gib:.1f} GiB of memory but {have / gib:.1f} GiB is available here; "
           "the kernel would kill it part-way. Use a smaller preset (debug, small, 0.5b) or a machine with more "
           "memory, or pass --force true to try anyway")  # fmt: skip
    if not force:
        raise ConfigError(msg + ".")
    print(f"[motvla] warning: {msg}: --force given, trying", flush=True)


def _sync(device: torch.device) -> Callable[[], None]:
    return torch.cuda.synchronize if device.type == "cuda" else (lambda: None)


@torch.no_grad()
def bench_backbone(model, *, image: np.ndarray, prompt: str, max_new_tokens: int, warmup: int, iters: int,
                   device: torch.device) -> dict[str, dict[str, float]]:  # fmt: skip
    """prefill / fast / slow reasoning of ``model`` (already on ``device`` in its dtype)."""
    from motvla.model.backbone import KVCache

    sync = _sync(device)

    def prefill():
        i, lay, pv = model.encode(prompt, image)
        h = model.generalist(model.embed(i, pv), lay, KVCache())
        return model.lm_head(model.norm(h[:, -1])).argmax(-1)

    def slow():
        return model.slow_reason(prompt, image, max_new_tokens=max_new_tokens, stop_at_eos=False)

    if len(slow().token_ids[0]) != max_new_tokens:
        raise RuntimeError(
            "slow reasoning stopped before max_new_tokens: the timing would not be of the protocol"
        )
    fns = {"prefill": prefill, "fast": lambda: model.fast_reason(prompt, image), "slow": slow}
    return {k: summary(time_fn(f, warmup, iters, sync)) for k, f in fns.items()}


@torch.no_grad()
def bench_policy(policy, *, observation: dict[str, Any], schedulers: list[tuple[str, int]], warmup: int, iters: int,
                 device: torch.device) -> dict[str, dict[str, float]]:  # fmt: skip
    """Denoising per (sampler, steps), one plan, and the policy's step (the action rate) of ``policy``."""
    from motvla.model.diffusion import denoise, sample_scheduler

    sync = _sync(device)
    out: dict[str, dict[str, float]] = {}
    policy.reset(seed=0)
    policy.act(observation)  # the windows and the h^DE cache for the denoising timings
    c = policy.expert.config
    state = torch.from_numpy(np.stack(policy.states))[None].to(device)
    frames = torch.from_numpy(np.stack(policy.frames))[None].to(device) if c.use_images else None
    hde, mask = policy.hde_cache if policy.hde_cache else (None, None)
    for sampler, steps in schedulers:
        sched = sample_scheduler(policy.spec.scheduler, sampler, steps)

        def run(sched=sched):
            cond, cm = policy.expert.encode_condition(state, frames, hde, mask)
            return denoise(policy.expert, sched, cond, cm)

        out[f"denoise {sampler} {steps}"] = summary(time_fn(run, warmup, iters, sync))

    def plan():
        policy.queue.clear()
        policy.last_reason_t = None  # reasoning due, as at a chunk boundary
        policy.act(observation)

    out["plan"] = summary(time_fn(plan, warmup, iters, sync))
    policy.reset(seed=0)
    n = policy.spec.n_action_steps
    out["act"] = summary(time_fn(lambda: policy.act(observation), warmup * n, iters * n, sync))
    return out


def _observation(policy, rng: np.random.Generator) -> dict[str, Any]:
    """A random observation inside the policy's training range (a checkpoint's policy refuses states far outside)."""
    obs: dict[str, Any] = {}
    for k in policy.spec.state_keys:
        st = policy.state_norm[k].stats
        obs[k] = rng.uniform(np.asarray(st["min"]), np.asarray(st["max"])).astype(np.float32)
    s = policy.spec.image_size or policy.expert.config.image_size
    obs["rgb"] = rng.integers(0, 255, (s, s, 3), np.uint8)
    return obs


def preset_policy(preset: str, seed: int = 0):
    """A random MoTVLA of ``preset`` with an action expert of the shipped stage-2 size (what ``motvla bench
    --preset`` times when no checkpoint is given): the cost of the architecture, not of trained weights."""
    from motvla import MoTVLA
    from motvla.inference.policy import Policy
    from motvla.model.action_expert import ActionExpert, ActionExpertConfig

    torch.manual_seed(seed)
    backbone = MoTVLA.from_preset(preset).eval()
    cfg = ActionExpertConfig(action_dim=7, state_dim=25, hde_dim=backbone.config.hidden_size, image_size=64,
                             num_queries=backbone.config.num_queries)  # fmt: skip
    stats = lambda d: {"min": [-1.0] * d, "max": [1.0] * d, "mean": [0.0] * d, "std": [1.0] * d}  # noqa: E731
    return Policy.build(ActionExpert(cfg).eval(), backbone=backbone, hde="online", task_prompts=["Pick up the red cube."],
                  scheduler={"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2",
                                    "prediction_type": "epsilon", "clip_sample": True},
                  normalization={"state": stats(25), "actions": stats(7)}, state_keys=["state"],
                  image_size=64, control_mode="pd_ee_delta_pose")  # fmt: skip


def run(
    checkpoint: str | None = None,
    preset: str = "small",
    device: str = "cpu",
    dtype: str = "bf16",
    iters: int = 50,
    warmup: int = 5,
    max_new_tokens: int = 16,
    prompt_tokens: int = 32,
    schedulers: list[str] | None = None,
    compile: bool = False,
    threads: int = 0,
    force: bool = False,
) -> dict[str, Any]:
    """The record of one benchmark (see the module docstring); ``schedulers``: ``"ddim:10"``-style entries.
    ``force``: build a preset even where :func:`check_memory` finds too little memory for it."""
    from motvla.inference.policy import Policy
    from motvla.model.config import PRESETS

    if iters < 1 or warmup < 0:
        raise ConfigError(f"--iters must be >= 1 and --warmup >= 0, got {iters}, {warmup}")
    if prompt_tokens < 1 or max_new_tokens < 1:
        raise ConfigError(
            f"--prompt_tokens and --max_new_tokens must be >= 1, got {prompt_tokens}, {max_new_tokens}"
        )
    if not checkpoint:
        if preset not in PRESETS:
            raise ConfigError(f"--preset is one of {sorted(PRESETS)}, got {preset!r}")
        # before anything is built: the context (a preset's config costs nothing), then the memory
        _check_context(PRESETS[preset]().max_position_embeddings, prompt_tokens, 0, max_new_tokens)
        check_memory(
            preset_bytes(preset),
            f"bench --preset {preset} (built in fp32{', then cast to bf16' if dtype == 'bf16' else ''})",
            force,
        )
    scheds = []
    for s in schedulers or DEFAULT_SCHEDULERS:
        name, _, steps = str(s).partition(":")
        if name not in ("ddim", "ddpm") or not steps.isdigit() or int(steps) < 1:
            raise ConfigError(f"a scheduler is ddim:<steps> or ddpm:<steps> (e.g. ddim:10), got {s!r}")
        scheds.append((name, int(steps)))
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda but no CUDA device is visible; use --device cpu")
    if threads:
        torch.set_num_threads(threads)
    dt = {"bf16": torch.bfloat16, "fp32": torch.float32}.get(dtype)
    if dt is None:
        raise ConfigError(f"--dtype is bf16 or fp32, got {dtype!r}")
    if checkpoint:
        policy = Policy.from_checkpoint(checkpoint)
        source = checkpoint
    else:
        policy = preset_policy(preset)
        source = f"preset {preset} (random weights)"
    # weights cast (not autocast): on CPU autocast over fp32 weights slows autoregressive decoding
    policy.expert.to(device=dev, dtype=dt)
    policy.device = dev
    if policy.backbone is not None:
        policy.backbone.to(device=dev, dtype=dt)
    compiled = None
    if compile:
        try:
            policy.expert.forward = torch.compile(policy.expert.forward)
            compiled = "action expert"
        except Exception as e:  # a missing compiler is reported in the record, not fatal
            compiled = f"failed: {type(e).__name__}: {e}"
    rng = np.random.default_rng(0)
    obs = _observation(policy, rng)
    record: dict[str, Any] = {
        "source": source,
        "device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU ({platform.processor() or platform.machine()}), {torch.get_num_threads()} threads",
        "dtype": dtype, "iters": iters, "warmup": warmup, "max_new_tokens": max_new_tokens, "compile": compiled,
        "torch": torch.__version__, "n_action_steps": policy.spec.n_action_steps,
        "action_expert_params": sum(p.numel() for p in policy.expert.parameters()),
        "timings": {},
    }  # fmt: skip
    if policy.backbone is not None:
        m = policy.backbone
        size = m.config.vision.image_size
        image = rng.integers(0, 255, (size, size, 3), np.uint8)
        # the template and the image's tokens, then the prompt (the refusal before it is built: a long one takes time)
        overhead = int(m.encode("", image)[0].shape[1])
        _check_context(m.config.max_position_embeddings, prompt_tokens, overhead,
                       max(max_new_tokens, m.config.num_queries))  # fmt: skip
        prompt = prompt_with_tokens(m, prompt_tokens)
        record["backbone_params"] = sum(p.numel() for p in m.parameters())
        record["prefix_tokens"] = int(m.encode(prompt, image)[0].shape[1])
        record["timings"].update(bench_backbone(m, image=image, prompt=prompt, max_new_tokens=max_new_tokens,
                                                warmup=warmup, iters=iters, device=dev))  # fmt: skip
    record["timings"].update(bench_policy(policy, observation=obs, schedulers=scheds, warmup=warmup, iters=iters,
                                          device=dev))  # fmt: skip
    t = record["timings"]
    record["action_hz"] = 1e3 / t["act"]["mean_ms"]  # mean over whole chunks: the rate a robot gets
    if "fast" in t:
        record["fast_over_prefill"] = t["fast"]["p50_ms"] / t["prefill"]["p50_ms"]
        record["fast_hz_over_slow_hz"] = t["slow"]["p50_ms"] / t["fast"]["p50_ms"]
    return record


def _check_context(limit: int, prompt_tokens: int, overhead: int, after: int) -> None:
    """Refuses a ``--prompt_tokens`` whose sequence (``overhead`` template and image tokens, the prompt, then
    ``after`` positions: the new tokens of slow reasoning or the queries of fast reasoning) exceeds the model's
    ``max_position_embeddings``, by name, before the prompt is built."""
    if overhead + prompt_tokens + after > limit:
        raise ConfigError(
            f"--prompt_tokens {prompt_tokens} is longer than the model's context: with "
            + (f"{overhead} template and image tokens and " if overhead else "")
            + f"{after} positions after the prompt (--max_new_tokens / the queries) it needs "
            f"{overhead + prompt_tokens + after} positions, past max_position_embeddings {limit}; pass --prompt_tokens "
            f"<= {max(limit - overhead - after, 0)}"
        )


def format_record(r: dict[str, Any]) -> str:
    lines = [f"{r['source']} | {r['device']} | {r['dtype']} | {r['iters']} iters after {r['warmup']} warm-up"
             + (f" | torch.compile: {r['compile']}" if r.get("compile") else "")]  # fmt: skip
    if "backbone_params" in r:
        lines[0] += (
            f" | backbone {r['backbone_params'] / 1e6:.1f}M params, prefix {r['prefix_tokens']} tokens"
        )
    lines.append(f"{'':30s}{'p50 ms':>10s}{'p90 ms':>10s}{'p99 ms':>10s}{'Hz (p50)':>10s}")
    labels = {"prefill": "generalist prefill", "fast": "fast reasoning", "slow": f"slow reasoning {r['max_new_tokens']} tok",
              "plan": "plan (reason + denoise)", "act": "policy step (act; Hz: mean)"}  # fmt: skip
    for k, s in r["timings"].items():
        hz = r["action_hz"] if k == "act" else s["hz"]  # most steps pop a queued action: the mean is the rate
        lines.append(
            f"{labels.get(k, k):30s}{s['p50_ms']:10.2f}{s['p90_ms']:10.2f}{s['p99_ms']:10.2f}{hz:10.1f}"
        )
    lines.append(f"action rate: {r['action_hz']:.1f} Hz (a chunk of {r['n_action_steps']} planned every "
                 f"{r['n_action_steps']} steps, mean over chunks)")  # fmt: skip
    if "fast" in r["timings"]:
        lines.append(
            f"fast / prefill latency {r['fast_over_prefill']:.2f}x; fast Hz / slow Hz {r['fast_hz_over_slow_hz']:.2f}x"
        )
        paper = ", ".join(
            f"{m} {d['H100']} Hz (H100), {d['A6000']} Hz (A6000)" for m, d in PAPER_REASONING_HZ.items()
        )
        lines.append(f"reasoning frequency: ours {r['timings']['fast']['hz']:.1f} Hz (fast, p50) on {r['device']}; "
                     f"paper: {paper}")  # fmt: skip
    return "\n".join(lines)
