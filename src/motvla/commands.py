"""motvla's own commands (everything but LightningCLI's ``fit|validate|test|predict``), as typed functions.

Their signatures and docstrings are the command line (:mod:`motvla.cli` exposes them through jsonargparse, as
litgpt does): every argument has a type, a default where it is optional, and its help from the ``Args:``
section; each command takes ``--config`` (a YAML of its arguments) and ``--print_config``. Heavy imports
(torch, the simulator) happen inside the functions, so ``motvla --help`` answers without them. A user mistake
raises ``ValueError`` / ``FileNotFoundError`` (or a checkpoint, simulator or missing-extra error) whose message
says what to change; the CLI prints it on one line and exits 2.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Literal

Preset = Literal["debug", "small", "0.5b", "7b"]
"""The named size presets (``motvla.model.config.PRESETS``)."""


def _load_model(checkpoint: str | None, preset: str, force: bool = False):
    """A save_pretrained directory, a stage-1 checkpoint (a ``.ckpt`` file, or the directory a sharding strategy
    writes: its backbone), or a random preset."""
    from motvla import MoTVLA
    from motvla.inference.checkpoints import load_stage1, sharded_format

    if checkpoint and (checkpoint.endswith(".ckpt") or sharded_format(checkpoint)):
        return load_stage1(checkpoint)[0]
    if checkpoint:
        if not Path(checkpoint).is_dir():
            raise FileNotFoundError(
                f"no model directory at {checkpoint}; pass a MoTVLA.save_pretrained directory or a stage-1 "
                "checkpoint file (runs/de_sft/checkpoints/last.ckpt)."
            )
        return MoTVLA.from_pretrained(checkpoint)
    from motvla.inference.bench import check_memory, preset_bytes

    # a preset bigger than the memory would be killed by the kernel with no message
    check_memory(preset_bytes(preset), f"--preset {preset} (built in fp32)", force)
    return MoTVLA.from_preset(preset)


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
    model = _load_model(checkpoint, preset).eval()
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
    """
    model = _load_model(checkpoint, preset, force).eval()
    images = None
    if image:
        if not Path(image).is_file():
            raise FileNotFoundError(f"no image file at {image}")
        from PIL import Image

        try:
            images = Image.open(image)
            images.load()
        except OSError as e:  # PIL's UnidentifiedImageError among them
            raise ValueError(f"{image} is not an image file PIL can read ({e}); pass a PNG or JPEG.") from e
    if mode == "fast":
        values = None
        if state:
            try:
                values = [float(x) for x in state.split(",")]
            except ValueError as e:
                raise ValueError(f"--state must be comma-separated numbers, got {state!r}") from e
        print(model.fast_reason(prompt, images, state=values).text[0])
    else:
        print(model.slow_reason(prompt, images, max_new_tokens=max_new_tokens).text[0])


def evaluate(
    checkpoint: str | list[str],
    env: list[str] | None = None,
    episodes: int = 50,
    seed_start: int | None = None,
    max_steps: int | None = None,
    n_action_steps: int | None = None,
    reason_every: int | None = None,
    sampler: Literal["ddim", "ddpm"] | None = None,
    num_inference_steps: int | None = None,
    backbone_ckpt: str | None = None,
    videos: int = 0,
    out: str | None = None,
    workers: int = 1,
    steer: bool = False,
    training_seeds: bool = False,
    token: str | None = None,
) -> list[dict]:
    """Closed-loop success of a stage-2 checkpoint on unseen ManiSkill seeds (success_once / success_at_end).

    Args:
        checkpoint: a stage-2 checkpoint (runs/ae_dp*/checkpoints/last.ckpt), or several as a list
            (``'[runs/a/checkpoints/step002000.ckpt, runs/a/checkpoints/step004000.ckpt]'``: a learning curve, or
            methods side by side), each on the same seeds; every result records its ``checkpoint``. A
            ``ws://HOST:PORT`` address evaluates the policy ``motvla serve`` serves there, exactly as a local one
            (each worker its own connection and episode state).
        env: tasks (default: the one each checkpoint was trained on).
        episodes: episodes (seeds) per task.
        seed_start: first evaluation seed (default 1,000,000, above every demonstration seed).
        max_steps: episode length (default: the task's).
        n_action_steps: actions executed per denoised chunk (default: the checkpoint's).
        reason_every: environment steps between fast-reasoning calls (default: once per chunk).
        sampler: the denoising sampler (default: the checkpoint's).
        num_inference_steps: denoising steps (default: the checkpoint's).
        backbone_ckpt: the stage-1 checkpoint (default: the one the checkpoint records).
        videos: save the first N episodes as mp4 into ``out``.
        out: write results.json, the evaluation's config.yaml and the videos here.
        workers: processes that roll out episodes in parallel (each loads the policy and gets the machine's cores
            divided among them); the per-episode results are those of one process (each episode is seeded by its
            seed).
        steer: on a language-steered task (PickCubeChoice-v1), play every seed once with each target named in the
            prompt (the paper's steerability test); the results add, per target, how often the object that reached
            the goal was the named one (``steering``).
        training_seeds: play the demos' own seeds (``seed_start`` from 0) instead of unseen ones: whether a
            policy solves the scenes it was trained on (a correctness check; the figure to report is unseen seeds).
        token: a served policy's shared token (default ``$MOTVLA_SERVE_TOKEN``).
    """
    if workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1 (episodes per task), got {episodes}")
    if videos < 0:
        raise ValueError(f"--videos must be >= 0, got {videos}")
    if videos and not out:
        raise ValueError("--videos needs --out (the directory the videos go to)")
    from contextlib import nullcontext

    from motvla.locks import OutputLock

    # ``out`` is locked from the start: a second evaluation into it is refused before it runs, instead of
    # replacing this one's results and videos when it finishes.
    checkpoints = [checkpoint] if isinstance(checkpoint, str) else list(checkpoint)
    if not checkpoints:
        raise ValueError("no checkpoint given: pass a stage-2 checkpoint or a list of them")
    served = [c for c in checkpoints if _is_url(c)]
    if served and any(
        v is not None for v in (n_action_steps, reason_every, sampler, num_inference_steps, backbone_ckpt)
    ):
        raise ValueError(
            "a served policy's n_action_steps, reason_every, sampler, num_inference_steps and backbone are the "
            "server's: pass them to `motvla serve`, not to evaluate"
        )
    missing = [c for c in checkpoints if not _is_url(c) and not Path(c).exists()]
    if missing:  # all of them named before any is evaluated
        raise FileNotFoundError(
            f"no stage-2 checkpoint at {', '.join(missing)}; train one with `motvla fit --config stages/ae_dp.yaml`"
        )
    with OutputLock(out, what="motvla evaluate") if out else nullcontext():
        return _evaluate(checkpoints, env, episodes, seed_start, max_steps, n_action_steps, reason_every,
                         sampler, num_inference_steps, backbone_ckpt, videos, out, workers, steer,
                         training_seeds, token)  # fmt: skip


def _is_url(checkpoint: str) -> bool:
    return str(checkpoint).startswith(("ws://", "wss://"))


def _evaluate(
    checkpoints: list[str],
    env: list[str] | None,
    episodes: int,
    seed_start: int | None,
    max_steps: int | None,
    n_action_steps: int | None,
    reason_every: int | None,
    sampler: str | None,
    num_inference_steps: int | None,
    backbone_ckpt: str | None,
    videos: int,
    out: str | None,
    workers: int = 1,
    steer: bool = False,
    training_seeds: bool = False,
    token: str | None = None,
) -> list[dict]:
    # No process-wide autograd switch: Policy.act and its reasoning run under no_grad themselves.
    from functools import partial

    from motvla.locks import temp_path
    from motvla.policy import Policy
    from motvla.sim.demos import EVAL_SEED_START
    from motvla.sim.parallel import make_pool, parallel_rollout
    from motvla.sim.rollout import eval_seeds, format_results, rollout, summarize
    from motvla.sim.tasks import task

    if seed_start is None:
        seed_start = 0 if training_seeds else EVAL_SEED_START
    seeds = eval_seeds(episodes, seed_start, training_seeds)
    results = []
    pool = None
    try:
        for checkpoint in checkpoints:
            if _is_url(checkpoint):
                from motvla.serving.client import RemotePolicy

                load = partial(RemotePolicy, checkpoint, token)
            else:
                load = partial(
                    Policy.from_checkpoint,
                    checkpoint,
                    backbone_ckpt=backbone_ckpt,
                    n_action_steps=n_action_steps,
                    reason_every=reason_every,
                    sampler=sampler,
                    num_inference_steps=num_inference_steps,
                )
            policy = load()  # here too: a bad checkpoint fails before any worker starts
            if pool is None and workers > 1:
                pool = make_pool(workers)
            envs = env or [policy.env_id]
            if steer and not all(task(e).targets for e in envs):
                raise ValueError(
                    f"--steer needs language-steered tasks (with targets, e.g. PickCubeChoice-v1); {envs} has "
                    f"{[e for e in envs if not task(e).targets]} without"
                )
            for env_id in envs:
                parts = []
                for target in task(env_id).targets if steer else (None,):
                    if pool is None:
                        r = rollout(
                            policy, env_id, seeds, max_steps=max_steps, video_episodes=videos, target=target
                        )
                    else:
                        r = parallel_rollout(load, env_id, seeds, workers=workers, max_steps=max_steps,
                                             video_episodes=videos, pool=pool, target=target)  # fmt: skip
                    parts.append(r)
                res = (
                    parts[0]
                    if len(parts) == 1
                    else summarize(
                        env_id,
                        [e for r in parts for e in r["per_episode"]],
                        sum(r["seconds"] for r in parts),
                        [v for r in parts for v in r["videos"]],
                    )
                )
                res["checkpoint"] = str(checkpoint)
                results.append(res)
                _report_errors(res)
                if len(checkpoints) > 1:
                    print(f"[motvla evaluate] {checkpoint}\n{format_results([res])}", flush=True)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    print(format_results(results))
    if out:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        for r in results:
            # one checkpoint: <env>-<i>.mp4 as before; several: the checkpoint's index first
            stem = (
                r["env_id"]
                if len(checkpoints) == 1
                else f"{checkpoints.index(r['checkpoint'])}-{r['env_id']}"
            )
            for i, v in enumerate(r.pop("videos")):
                _write_video(d / f"{stem}-{i}.mp4", v)
        tmp = temp_path(d / "results.json")
        tmp.write_text(json.dumps(results, indent=2))
        tmp.replace(d / "results.json")
        print(f"[motvla evaluate] results -> {d / 'results.json'}")
    return results


def table(
    results: dict[str, str | list[str]] | None = None,
    out: str = "runs/table",
    run: bool = False,
    tasks: list[str] | None = None,
    data: str = "data/default",
    backbone: str | None = None,
    demos: int | None = None,
    distractors: int = 0,
    stage1_steps: int | None = None,
    stage2_steps: int | None = None,
    episodes: int = 100,
    workers: int = 2,
    target_token: bool = True,
    set: list[str] | None = None,
    dry_run: bool = False,
) -> None:
    """The paper's manipulation table (Table 2) in miniature: from `motvla evaluate --out` results, or (``--run``)
    made end to end, resumably.

    Args:
        results: method name -> the ``--out`` directory of its evaluation (or its results.json), or a list of them
            (one per task), e.g. ``'{MoTVLA: runs/eval/motvla, DP: runs/eval/dp}'``. The columns named MoTVLA and DP
            get the paper's figures beside ours and their difference with its 95% interval.
        out: where table.md, table.png and table.json go (with ``--run``: every step's outputs too).
        run: make the table (:class:`motvla.manipulation.TableRun`): each task's demos where missing, stage 1 unless
            ``--backbone``, each task's h^DE cache, MoTVLA and plain DP trained on the same demos with the same
            budget, each evaluated on ``--episodes`` unseen seeds; a rerun skips finished steps.
        tasks: the rows (default PickCube-v1, StackCube-v1 and the language-steered PickCubeChoice-v1).
        data: the data root; a task's demos are ``<data>/maniskill/<task>``.
        backbone: a stage-1 checkpoint to use (default: train stages/de_sft.yaml on ``data``).
        demos: demos kept for a task whose demos are missing, seeds tried until then (default 80; 300 for the peg and
            the tool).
        distractors: distractor cubes in every scene (0-5).
        stage1_steps, stage2_steps: training steps (default: the stage files').
        episodes: evaluation seeds per task (the steering task: per target).
        workers: demo and evaluation processes.
        target_token: on a steered task, MoTVLA reads the named object through the target token (beyond the paper:
            measured 0.98 against the paper's state space's 0.06 on PickCubeChoice-v1); false = the paper's.
        set: ``key=value`` overrides (dotted keys, YAML values) for every derived stage file; ``PATTERN:key=value``
            for those whose name (``<task>-<method>``, ``stage1-fit``) matches the shell pattern, e.g.
            ``*-motvla:model.init_args.expert.hde_global=true`` for the MoTVLA column only.
        dry_run: write every step's stage file (``<out>/configs``) and print its command; run nothing.
    """
    from motvla.manipulation import TABLE_TASKS, TableRun, collect, markdown, write

    if run:
        if results:
            raise ValueError("--run makes the results; drop --results (or drop --run to tabulate them)")
        t = TableRun(out=Path(out), data=data, tasks=tuple(tasks or TABLE_TASKS), demos=demos,
                     distractors=distractors, backbone=backbone, stage1_steps=stage1_steps,
                     stage2_steps=stage2_steps, episodes=episodes, workers=workers, target_token=target_token,
                     overrides=tuple(set or ()), dry_run=dry_run)()  # fmt: skip
        if dry_run:
            print("\n".join(t["configs"]))
            return
        print(markdown(t))
        print(f"[motvla table] -> {Path(out) / 'table.md'}, {Path(out) / 'table.png'}")
        return
    if not results:
        raise ValueError(
            "pass --results '{MoTVLA: DIR, DP: DIR}' (evaluations to tabulate) or --run (make them)"
        )
    t = collect(results)
    d = write(out, t)
    print(markdown(t))
    print(f"[motvla table] -> {d / 'table.md'}, {d / 'table.png'}")


def _report_errors(res: dict) -> None:
    for e in res["per_episode"]:
        if e["error"]:
            print(f"[motvla evaluate] {res['env_id']} seed {e['seed']}: {e['error']}", file=sys.stderr)


def _write_video(path, frames) -> None:
    try:
        import imageio.v2 as imageio

        imageio.mimsave(path, list(frames), fps=20)
    except Exception as e:  # no ffmpeg backend: keep the numbers, say why the video is missing
        print(f"[motvla evaluate] could not write {path}: {e}", file=sys.stderr)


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


def export(ckpt: str, out: str, merge_lora: bool = False) -> None:
    """Consolidates a stage checkpoint (a .ckpt file or a DeepSpeed / FSDP2 sharded directory) into a directory
    that loads without Lightning: MoTVLA.from_pretrained for stage 1, Policy.from_checkpoint for stage 2.

    Args:
        ckpt: the checkpoint (runs/<stage>/checkpoints/last.ckpt: a file, or a directory under ZeRO / FSDP2).
        out: the directory to write (config.json, model.safetensors, tokenizer; stage 2: policy.json,
            action_expert.safetensors and backbone/).
        merge_lora: fold LoRA adapters into the expert's weights instead of writing peft's adapter files.
    """
    from motvla.export import export as run

    path = run(ckpt, out, merge_lora=merge_lora)
    print(f"exported {ckpt} -> {path}")


def ablate(
    out: str = "runs/ablation",
    data: str = "data/default",
    variants: list[str] | None = None,
    state_dim: int = 0,
    stage0_steps: int | None = None,
    stage1_steps: int | None = None,
    stage2_steps: int | None = None,
    episodes: int = 100,
    policy: bool = True,
    set: list[str] | None = None,
    dry_run: bool = False,
) -> None:
    """The paper's ablation table in miniature: the grid of variants through every stage, resumable.

    Runs stage 0 once, then for each variant stage 1, its held-out reasoning tests (before and after stage 1),
    the StackCube-v1 feature cache, stage 2 (privileged-state variant) and a closed-loop evaluation on unseen seeds;
    writes ``<out>/ablation.md`` (the table, the paper's figures beside), ``ablation.png`` and ``ablation.json``, and
    logs every run to W&B grouped by variant. Rerunning skips finished steps and resumes a cut-short fit.

    Args:
        out: the grid's directory.
        data: the data root (``motvla data default --out <data>``).
        variants: which columns (default all): generalist_only, scratch, motvla, finetuned, dp.
        state_dim: the domain expert's state token width (0: the paper's image-only expert; 25: the Panda's state).
        stage0_steps, stage1_steps, stage2_steps: training steps (default: the stage files').
        episodes: evaluation episodes (seeds) per variant; 0 skips evaluation.
        policy: run stage 2 and the evaluation (false: the reasoning rows only).
        set: ``key=value`` overrides (dotted keys, YAML values) applied to every derived stage file, e.g.
            ``data.init_args.num_workers=0``; ``PATTERN:key=value`` to those whose name (``<variant>-<step>``)
            matches the shell pattern.
        dry_run: write every step's stage file (``<out>/configs/<variant>-<step>.yaml``) and print its command; run
            nothing.
    """
    from motvla.ablation import VARIANTS, Grid, markdown

    grid = Grid(
        out=Path(out),
        data=data,
        variants=tuple(variants or VARIANTS),
        state_dim=state_dim,
        stage0_steps=stage0_steps,
        stage1_steps=stage1_steps,
        stage2_steps=stage2_steps,
        episodes=episodes,
        policy=policy,
        overrides=tuple(set or ()),
        dry_run=dry_run,
    )
    results = grid()
    if dry_run:
        print(f"[motvla ablate] {len(results['configs'])} stage files -> {Path(out) / 'configs'}")
        return
    print(markdown(results))
    print(f"[motvla ablate] table -> {Path(out) / 'ablation.md'}, figure -> {Path(out) / 'ablation.png'}")
