"""motvla's own commands (everything but LightningCLI's ``fit|validate|test|predict``), as typed functions.

Their signatures and docstrings are the command line (:mod:`motvla.cli` exposes them through jsonargparse, as
litgpt does): every argument has a type, a default where it is optional, and its help from the ``Args:``
section; each command takes ``--config`` (a YAML of its arguments) and ``--print_config``. Heavy imports
(torch, the simulator) happen inside the functions, so ``motvla --help`` answers without them. A user mistake
raises one of motvla's own errors (:mod:`motvla.core.errors`: config, checkpoint, data, simulator, a missing path
or extra) whose message says what to change; the CLI prints it on one line and exits 2.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from motvla.core.errors import ConfigError, DataError, MissingPathError
from motvla.core.names import DType, Preset

if TYPE_CHECKING:
    import numpy as np


def load_model(
    checkpoint: str | None, preset: Preset, force: bool = False, device: str = "cpu", dtype: str = "fp32"
):
    """A save_pretrained directory, a stage-1 checkpoint (a ``.ckpt`` file, or the directory a sharding strategy
    writes: its backbone), or a random preset; on ``device`` in ``dtype`` (:mod:`motvla.inference.placement`)."""
    from motvla.inference.placement import placement

    place = placement(device, dtype)  # a device that is not there is named before anything is built
    return _built_model(checkpoint, preset, force, place)


def _built_model(checkpoint: str | None, preset: Preset, force: bool, place):
    from motvla import MoTVLA
    from motvla.inference.checkpoints import load_stage1, sharded_format

    if checkpoint and (checkpoint.endswith(".ckpt") or sharded_format(checkpoint)):
        return load_stage1(checkpoint, place=place)[0]
    if checkpoint:
        if not Path(checkpoint).is_dir():
            raise MissingPathError(
                f"no model directory at {checkpoint}; pass a MoTVLA.save_pretrained directory or a stage-1 "
                "checkpoint file (runs/de_sft/checkpoints/last.ckpt)."
            )
        return place.place(MoTVLA.from_pretrained(checkpoint))
    from motvla.inference.bench import check_memory, preset_bytes

    # a preset bigger than the memory would be killed by the kernel with no message
    check_memory(preset_bytes(preset), f"--preset {preset} (built in fp32)", force)
    return place.place(MoTVLA.from_preset(preset))


def read_image(path: str, size: int | None = None) -> np.ndarray:
    """An image file as (H, W, 3) uint8; resized to ``size`` (PIL bicubic, as the VQA loader does) if given."""
    import numpy as np
    from PIL import Image, UnidentifiedImageError

    if not Path(path).is_file():
        raise MissingPathError(f"no image file at {path}")
    try:
        with Image.open(path) as im:
            img = np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError) as e:
        raise DataError(f"{path} is not an image file PIL can read ({e})") from e
    if size is not None and img.shape[:2] != (size, size):
        from motvla.model.vision import resize_image

        img = resize_image(img, size)
    return img


def _demo_image(size: int):
    """A deterministic test scene: a red and a green square on a grey table."""
    import numpy as np

    img = np.full((size, size, 3), 128, np.uint8)
    s = max(size // 6, 1)
    img[size // 2 : size // 2 + s, size // 5 : size // 5 + s] = (200, 30, 30)
    img[size // 2 : size // 2 + s, 3 * size // 5 : 3 * size // 5 + s] = (30, 180, 40)
    return img


def demo(
    preset: Preset = "debug", checkpoint: str | None = None, max_new_tokens: int = 16, seed: int = 0
) -> None:
    """Fast vs slow reasoning on the embedded default (random weights unless a checkpoint is given), on CPU.

    Args:
        preset: the random-init preset to build when no checkpoint is given.
        checkpoint: a MoTVLA.save_pretrained directory or a stage-1 checkpoint file.
        max_new_tokens: tokens of the slow-reasoning answer.
        seed: torch seed of the random init.
    """
    import torch

    torch.manual_seed(seed)
    t0 = time.perf_counter()
    model = load_model(checkpoint, preset).eval()
    n_params = sum(p.numel() for p in model.parameters())
    print(
        f"[motvla demo] model: {checkpoint or 'preset ' + preset} ({n_params / 1e6:.1f}M params, built in "
        f"{time.perf_counter() - t0:.1f}s)"
    )
    img = _demo_image(model.config.vision.image_size) if model.config.vision is not None else None
    task = "Your meta task is: stack the red cube on top of the green cube."
    question = "What do you see in the image?"
    model.fast_reason(task, img)  # warm-up
    t = time.perf_counter()
    fast = model.fast_reason(task, img)
    t_fast = time.perf_counter() - t
    t = time.perf_counter()
    slow = model.slow_reason(question, img, max_new_tokens=max_new_tokens, stop_at_eos=False)
    t_slow = time.perf_counter() - t
    print(f"[fast reasoning] prompt: {task!r}")
    print(f"  one forward, {model.config.num_queries} queries -> {fast.text[0]!r}")
    print(f"  h^DE {tuple(fast.hidden.shape)}, valid queries {int(fast.mask.sum())}, {t_fast * 1e3:.1f} ms")
    print(f"[slow reasoning] prompt: {question!r}")
    print(f"  {len(slow.token_ids[0])} tokens autoregressively -> {slow.text[0]!r}, {t_slow * 1e3:.1f} ms")
    print(f"[motvla demo] fast is {t_slow / t_fast:.1f}x the speed of {max_new_tokens}-token slow reasoning")
    if checkpoint is None:
        print("  (random weights: the text is noise until the stages are trained; see README.md)")


def reason(
    prompt: str,
    mode: Literal["fast", "slow"] = "fast",
    image: str | None = None,
    preset: Preset = "debug",
    checkpoint: str | None = None,
    max_new_tokens: int = 16,
    state: str | None = None,
    force: bool = False,
    device: str = "auto",
    dtype: DType = "auto",
) -> None:
    """Fast (domain expert, one forward) or slow (generalist, autoregressive) reasoning on one prompt.

    Args:
        prompt: the prompt, e.g. "Your meta task is: stack the red cube."
        mode: fast (token-wise prediction of the queries) or slow (generation by the generalist).
        image: an image file at the vision encoder's resolution.
        preset: the random-init preset when no checkpoint is given.
        checkpoint: a MoTVLA.save_pretrained directory or a stage-1 checkpoint (runs/de_sft/checkpoints/last.ckpt).
        max_new_tokens: tokens of a slow answer.
        state: comma-separated robot state for the fast-reasoning state token (models with state_dim > 0);
            write --state=-0.1,0.2 when the first value is negative.
        force: build a preset even where there is too little memory for it (otherwise refused, with the numbers).
        device: where the model reasons: auto (this process's GPU, else the CPU), cpu, cuda, cuda:N.
        dtype: what it computes in: auto (bf16 where the device has it natively, else fp32), fp32, bf16, fp16.
    """
    model = load_model(checkpoint, preset, force, device, dtype).eval()
    images = None
    if image:
        if not Path(image).is_file():
            raise MissingPathError(f"no image file at {image}")
        from PIL import Image

        try:
            images = Image.open(image)
            images.load()
        except OSError as e:  # PIL's UnidentifiedImageError among them
            raise DataError(f"{image} is not an image file PIL can read ({e}); pass a PNG or JPEG.") from e
    if mode == "fast":
        values = None
        if state:
            try:
                values = [float(x) for x in state.split(",")]
            except ValueError as e:
                raise ConfigError(f"--state must be comma-separated numbers, got {state!r}") from e
        print(model.fast_reason(prompt, images, state=values).text[0])
    else:
        print(model.slow_reason(prompt, images, max_new_tokens=max_new_tokens).text[0])


def doctor() -> None:
    """Checks what the optional parts need (simulator, CPU rendering, Java for METEOR) and says the fix for each."""
    import shutil
    import subprocess

    ok = True

    def report(name: str, good: bool, detail: str) -> None:
        nonlocal ok
        ok &= good
        print(f"[{'ok' if good else 'FAIL'}] {name}: {detail}")

    try:
        from motvla.sim.env import check_rendering, require_maniskill

        require_maniskill()
        import mani_skill

        report("ManiSkill", True, f"mani-skill {mani_skill.__version__}")
        try:
            info = check_rendering()
            report("CPU rendering", True, f"{info['env_id']} camera {info['image_shape']}")
        except Exception as e:
            report("CPU rendering", False, str(e))
    except Exception as e:
        report("ManiSkill", False, str(e))
    java = shutil.which("java")
    if java:
        v = subprocess.run([java, "-version"], capture_output=True, text=True).stderr.splitlines()[:1]
        report("Java (METEOR)", True, v[0] if v else java)
    else:
        report(
            "Java (METEOR)",
            False,
            "java not found; METEOR needs a JRE: apt-get install -y openjdk-17-jre-headless",
        )
    if not ok:
        raise SystemExit(1)


def export(checkpoint: str, out: str, merge_lora: bool = False) -> None:
    """Consolidates a stage checkpoint (a .ckpt file or a DeepSpeed / FSDP2 sharded directory) into a directory
    that loads without Lightning: MoTVLA.from_pretrained for stage 1, Policy.from_checkpoint for stage 2.

    Args:
        checkpoint: the checkpoint (runs/<stage>/checkpoints/last.ckpt: a file, or a directory under ZeRO /
            FSDP2).
        out: the directory to write (config.json, model.safetensors, tokenizer; stage 2: policy.json,
            action_expert.safetensors and backbone/).
        merge_lora: fold LoRA adapters into the expert's weights instead of writing peft's adapter files.
    """
    from motvla.inference.export import export as run

    path = run(checkpoint, out, merge_lora=merge_lora)
    print(f"exported {checkpoint} -> {path}")


def plan(
    config: list[str],
    gpus: int = 8,
    nodes: int = 1,
    gpu_memory: str = "80GB",
    json: bool = False,
    preset: Preset | None = None,
) -> None:
    """Per-GPU memory of a stage under each strategy (parameters, gradients, optimizer, activations), with a
    verdict per strategy against the GPU's memory.

    Args:
        config: the stage file, then fragments (``configs/strategy/<s>.yaml``), merged in order as ``motvla fit``
            merges its ``--config`` files; repeatable: ``--config stages/de_sft.yaml --config
            configs/strategy/zero3.yaml``.
        gpus: GPUs per node.
        nodes: nodes.
        gpu_memory: the memory of one GPU, e.g. 80GB.
        json: print one JSON object of bytes per GPU per strategy instead of the table.
        preset: count the backbone as this preset: plan a stage whose weights are not on disk yet.
    """
    from motvla.train.plan import plan as run

    run(config, gpus=gpus, nodes=nodes, gpu_memory=gpu_memory, as_json=json, preset=preset)
