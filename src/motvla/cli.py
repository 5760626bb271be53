"""The ``motvla`` command.

``motvla fit|validate|test|predict --config stages/<stage>.yaml`` runs LightningCLI (jsonargparse, with
omegaconf interpolation); typed ``__init__`` signatures of the stage modules and data modules are the
schema, and ``--print_config`` shows a run's whole configuration. The other subcommands are motvla's
own: ``demo`` (the embedded default) and ``reason`` (fast or slow reasoning from the command line).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable

LIGHTNING_SUBCOMMANDS = ("fit", "validate", "test", "predict")


def lightning_cli(args: list[str] | None) -> None:
    """LightningCLI over any LightningModule / LightningDataModule named by ``class_path`` in the YAML."""
    from lightning.pytorch import LightningDataModule, LightningModule
    from lightning.pytorch.cli import LightningCLI, SaveConfigCallback

    class SaveAndLogConfig(SaveConfigCallback):
        """Writes the resolved config next to the run (LightningCLI's own) and logs it to the logger (W&B)."""

        def save_config(self, trainer, pl_module, stage: str) -> None:
            if trainer.logger is not None:
                trainer.logger.log_hyperparams({"config": self.config.as_dict()})

    LightningCLI(
        LightningModule,
        LightningDataModule,
        subclass_mode_model=True,
        subclass_mode_data=True,
        parser_kwargs={"parser_mode": "omegaconf"},
        save_config_callback=SaveAndLogConfig,
        save_config_kwargs={"overwrite": True},
        args=args,
        auto_configure_optimizers=False,
    )


def _load_model(checkpoint: str | None, preset: str):
    """A save_pretrained directory, a stage-1 checkpoint file (``.ckpt``: its backbone), or a random preset."""
    from motvla import MoTVLA

    if checkpoint and checkpoint.endswith(".ckpt"):
        from motvla.inference.checkpoints import load_stage1

        return load_stage1(checkpoint)[0]
    if checkpoint:
        return MoTVLA.from_pretrained(checkpoint)
    return MoTVLA.from_preset(preset)


def _demo_image(size: int):
    """A deterministic test scene: a red and a green square on a grey table."""
    import numpy as np

    img = np.full((size, size, 3), 128, np.uint8)
    s = max(size // 6, 1)
    img[size // 2 : size // 2 + s, size // 5 : size // 5 + s] = (200, 30, 30)
    img[size // 2 : size // 2 + s, 3 * size // 5 : 3 * size // 5 + s] = (30, 180, 40)
    return img


def cmd_demo(ns: argparse.Namespace) -> None:
    """Fast vs slow reasoning on the debug preset (random weights): the machinery, end to end, on CPU."""
    import torch

    torch.manual_seed(ns.seed)
    t0 = time.perf_counter()
    model = _load_model(ns.checkpoint, ns.preset).eval()
    n_params = sum(p.numel() for p in model.parameters())
    print(
        f"[motvla demo] model: {ns.checkpoint or 'preset ' + ns.preset} ({n_params / 1e6:.1f}M params, built in {time.perf_counter() - t0:.1f}s)"
    )
    img = _demo_image(model.config.vision.image_size) if model.config.vision is not None else None
    task = "Your meta task is: stack the red cube on top of the green cube."
    question = "What do you see in the image?"
    model.fast_reason(task, img)  # warm-up
    t = time.perf_counter()
    fast = model.fast_reason(task, img)
    t_fast = time.perf_counter() - t
    t = time.perf_counter()
    slow = model.slow_reason(question, img, max_new_tokens=ns.max_new_tokens, stop_at_eos=False)
    t_slow = time.perf_counter() - t
    print(f"[fast reasoning] prompt: {task!r}")
    print(f"  one forward, {model.config.num_queries} queries -> {fast.text[0]!r}")
    print(f"  h^DE {tuple(fast.hidden.shape)}, valid queries {int(fast.mask.sum())}, {t_fast * 1e3:.1f} ms")
    print(f"[slow reasoning] prompt: {question!r}")
    print(f"  {len(slow.token_ids[0])} tokens autoregressively -> {slow.text[0]!r}, {t_slow * 1e3:.1f} ms")
    print(
        f"[motvla demo] fast is {t_slow / t_fast:.1f}x the speed of {ns.max_new_tokens}-token slow reasoning"
    )
    if ns.checkpoint is None:
        print("  (random weights: the text is noise until the stages are trained; see README.md)")


def cmd_reason(ns: argparse.Namespace) -> None:
    """One fast or slow reasoning call on a prompt (and optional image file)."""
    model = _load_model(ns.checkpoint, ns.preset).eval()
    images = None
    if ns.image:
        from PIL import Image

        images = Image.open(ns.image)
    if ns.mode == "fast":
        state = None
        if ns.state:
            try:
                state = [float(x) for x in ns.state.split(",")]
            except ValueError as e:
                raise SystemExit(f"--state must be comma-separated numbers, got {ns.state!r}") from e
        r = model.fast_reason(ns.prompt, images, state=state)
        print(r.text[0])
    else:
        r = model.slow_reason(ns.prompt, images, max_new_tokens=ns.max_new_tokens)
        print(r.text[0])


def cmd_data(ns: argparse.Namespace) -> None:
    """``motvla data <kind>``: build or inspect shard sets."""
    import json

    from motvla.data.formats import VQA_FORMAT
    from motvla.data.shards import write_shards

    if ns.kind == "procedural":
        from functools import partial

        from motvla.data.procedural import procedural_sample

        make = partial(procedural_sample, split=ns.split, seed=ns.seed, image_size=ns.image_size)
        m = write_shards(
            ns.out,
            make,
            ns.num,
            fmt=VQA_FORMAT,
            prefix=f"procedural-{ns.split}",
            samples_per_shard=ns.samples_per_shard,
            extra={"split": ns.split, "seed": ns.seed, "image_size": ns.image_size},
            desc=f"procedural VQA ({ns.split})",
        )
    elif ns.kind == "llava":
        from motvla.data.llava import llava_maker, read_items
        from motvla.model.prompting import load_tokenizer

        items = read_items(ns.json)
        make = llava_maker(
            items,
            ns.image_root,
            load_tokenizer(ns.tokenizer_dir),
            max_answer_tokens=ns.max_answer_tokens,
            long_answers=ns.long_answers,
            source=ns.source,
        )
        m = write_shards(
            ns.out,
            make,
            len(items),
            fmt=VQA_FORMAT,
            prefix=ns.source,
            samples_per_shard=ns.samples_per_shard,
            extra={"input": str(ns.json), "max_answer_tokens": ns.max_answer_tokens},
            desc=f"LLaVA-OV {ns.json}",
        )
    elif ns.kind == "maniskill":
        from motvla.data.shards import worker_pool
        from motvla.sim.dataset import build_task_data

        pool = worker_pool(ns.workers) if ns.workers > 1 else None
        try:
            for env_id in ns.env:
                summary = build_task_data(
                    ns.out,
                    env_id,
                    ns.episodes,
                    val_episodes=ns.val_episodes,
                    image_size=ns.image_size,
                    seed=ns.seed,
                    workers=ns.workers,
                    vqa_stride=ns.vqa_stride,
                    pool=pool,
                )
                print(json.dumps(summary, indent=2))
        finally:
            if pool is not None:
                pool.terminate()
        return
    elif ns.kind == "default":
        import time

        from motvla.sim.dataset import build_default_data

        t = time.perf_counter()
        root = build_default_data(ns.out, workers=ns.workers)
        print(f"[motvla data default] embedded default data ready in {root} ({time.perf_counter() - t:.0f}s)")
        for f in sorted(root.glob("maniskill/*/summary.json")):
            s = json.loads(f.read_text())
            print(
                f"  {s['env_id']}: kept {s['train']['kept']}/{s['train']['attempted']} train, "
                f"{s['val']['kept']}/{s['val']['attempted']} val demos"
            )
        return
    elif ns.kind == "cache-features":
        from motvla.stages.features import cache_features

        m = cache_features(ns.ckpt, ns.episodes, ns.out, batch_size=ns.batch_size)
        print(
            f"[motvla data cache-features] {m['num_samples']} episodes with h^DE "
            f"({m['features']['num_queries']} x {m['features']['hde_dim']}) -> {ns.out}"
        )
        return
    elif ns.kind == "stats":
        from motvla.data.stats import compute_episode_stats

        stats = compute_episode_stats(ns.dir)
        print(
            f"[motvla data stats] {stats['num_episodes']} episodes, {stats['num_frames']} frames -> {ns.dir}/manifest.json"
        )
        return
    else:  # inspect
        from motvla.data.shards import load_manifest

        m = load_manifest(ns.dir)
    summary = {
        k: m[k] for k in ("format", "num_samples", "num_shards", "sources", "modes", "filtered") if k in m
    }
    print(json.dumps(summary, indent=2))
    if m.get("filtered"):
        print(f"[motvla data] filtered out {sum(m['filtered'].values())} input(s); reasons above")


def cmd_evaluate(ns: argparse.Namespace) -> None:
    """``motvla evaluate CKPT``: success_once / success_at_end per task on unseen seeds, with a progress bar."""
    import json
    from pathlib import Path

    import torch

    from motvla.policy import Policy
    from motvla.sim.demos import EVAL_SEED_START
    from motvla.sim.rollout import eval_seeds, format_results, rollout

    torch.set_grad_enabled(False)
    policy = Policy.from_checkpoint(
        ns.checkpoint,
        backbone_ckpt=ns.backbone_ckpt,
        n_action_steps=ns.n_action_steps,
        reason_every=ns.reason_every,
        sampler=ns.sampler,
        num_inference_steps=ns.num_inference_steps,
    )
    envs = ns.env or [policy.env_id]
    seeds = eval_seeds(ns.episodes, ns.seed_start if ns.seed_start is not None else EVAL_SEED_START)
    results = []
    for env_id in envs:
        res = rollout(policy, env_id, seeds, max_steps=ns.max_steps, video_episodes=ns.videos)
        results.append(res)
        for e in res["per_episode"]:
            if e["error"]:
                print(f"[motvla evaluate] {env_id} seed {e['seed']}: {e['error']}", file=sys.stderr)
    print(format_results(results))
    if ns.out:
        out = Path(ns.out)
        out.mkdir(parents=True, exist_ok=True)
        for r in results:
            for i, v in enumerate(r.pop("videos")):
                _write_video(out / f"{r['env_id']}-{i}.mp4", v)
        (out / "results.json").write_text(json.dumps(results, indent=2))
        print(f"[motvla evaluate] results -> {out / 'results.json'}")


def _write_video(path, frames) -> None:
    try:
        import imageio.v2 as imageio

        imageio.mimsave(path, list(frames), fps=20)
    except Exception as e:  # no ffmpeg backend: keep the numbers, say why the video is missing
        print(f"[motvla evaluate] could not write {path}: {e}", file=sys.stderr)


def cmd_doctor(ns: argparse.Namespace) -> None:
    """Checks what the optional parts need (simulator, CPU rendering, Java for METEOR); says the fix for each."""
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


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="motvla",
        description="MoTVLA: train, evaluate and deploy. Lightning subcommands: "
        + ", ".join(LIGHTNING_SUBCOMMANDS)
        + " (e.g. `motvla fit --config stages/de_sft.yaml`; `motvla fit --help`).",
    )
    sub = p.add_subparsers(
        dest="command",
        metavar="{"
        + ",".join((*LIGHTNING_SUBCOMMANDS, "evaluate", "demo", "reason", "data", "doctor"))
        + "}",
    )
    for name in LIGHTNING_SUBCOMMANDS:
        sub.add_parser(name, help=f"LightningCLI {name} (see `motvla {name} --help`)", add_help=False)
    d = sub.add_parser("demo", help="fast vs slow reasoning on the embedded default (debug preset, CPU)")
    d.add_argument("--preset", default="debug")
    d.add_argument("--checkpoint", default=None, help="a directory written by MoTVLA.save_pretrained")
    d.add_argument("--max-new-tokens", type=int, default=16)
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=cmd_demo)
    r = sub.add_parser("reason", help="fast (domain expert) or slow (generalist) reasoning on one prompt")
    r.add_argument("prompt")
    r.add_argument("--mode", choices=("fast", "slow"), default="fast")
    r.add_argument("--image", default=None, help="an image file at the vision encoder's resolution")
    r.add_argument("--preset", default="debug")
    r.add_argument(
        "--checkpoint",
        default=None,
        help="a MoTVLA.save_pretrained directory or a stage-1 checkpoint (runs/de_sft/checkpoints/last.ckpt)",
    )
    r.add_argument("--max-new-tokens", type=int, default=16)
    r.add_argument(
        "--state",
        default=None,
        help="comma-separated robot state for the fast-reasoning state token (models with state_dim > 0); "
        "write --state=-0.1,0.2 when the first value is negative",
    )
    r.set_defaults(func=cmd_reason)
    ev = sub.add_parser(
        "evaluate", help="closed-loop success of a stage-2 checkpoint on unseen ManiSkill seeds"
    )
    ev.add_argument("checkpoint", help="a stage-2 checkpoint (runs/ae_dp*/checkpoints/last.ckpt)")
    ev.add_argument("--env", nargs="+", default=None, help="tasks (default: the one it was trained on)")
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed-start", type=int, default=None, help="first evaluation seed (default 1,000,000)")
    ev.add_argument("--max-steps", type=int, default=None, help="episode length (default: the task's)")
    ev.add_argument("--n-action-steps", type=int, default=None)
    ev.add_argument("--reason-every", type=int, default=None)
    ev.add_argument("--sampler", choices=("ddim", "ddpm"), default=None)
    ev.add_argument("--num-inference-steps", type=int, default=None)
    ev.add_argument("--backbone-ckpt", default=None, help="stage-1 checkpoint (default: the recorded one)")
    ev.add_argument("--videos", type=int, default=0, help="save the first N episodes as mp4 into --out")
    ev.add_argument("--out", default=None, help="write results.json (and videos) here")
    ev.set_defaults(func=cmd_evaluate)
    doc = sub.add_parser("doctor", help="check the simulator, CPU rendering and Java, with the fix for each")
    doc.set_defaults(func=cmd_doctor)

    data = sub.add_parser("data", help="build or inspect webdataset shard sets (see docs/data_format.md)")
    dsub = data.add_subparsers(dest="kind", required=True)
    pr = dsub.add_parser("procedural", help="the procedural shapes VQA set (the embedded general data)")
    pr.add_argument("--out", required=True)
    pr.add_argument("--num", type=int, default=2000)
    pr.add_argument("--split", choices=("train", "val", "test"), default="train")
    pr.add_argument("--seed", type=int, default=0)
    pr.add_argument("--image-size", type=int, default=64)
    pr.add_argument("--samples-per-shard", type=int, default=256)
    ll = dsub.add_parser("llava", help="LLaVA-OneVision-style JSON -> VQA shards")
    ll.add_argument("--json", required=True)
    ll.add_argument("--image-root", required=True)
    ll.add_argument("--out", required=True)
    ll.add_argument(
        "--max-answer-tokens", type=int, default=16, help="answers (+EOS) up to this are fast samples"
    )
    ll.add_argument("--long-answers", choices=("slow", "drop"), default="slow")
    ll.add_argument("--source", default="llava_ov")
    ll.add_argument("--tokenizer-dir", default=None)
    ll.add_argument("--samples-per-shard", type=int, default=256)
    ms = dsub.add_parser("maniskill", help="motion-planned ManiSkill demos -> episode + robot VQA shards")
    ms.add_argument("--env", nargs="+", required=True, help="e.g. StackCube-v1 PickCube-v1")
    ms.add_argument("--episodes", type=int, required=True, help="demos attempted per task (train + val)")
    ms.add_argument("--val-episodes", type=int, default=None, help="of which validation (default 10%%)")
    ms.add_argument("--out", required=True)
    ms.add_argument("--image-size", type=int, default=64)
    ms.add_argument("--seed", type=int, default=0)
    ms.add_argument("--workers", type=int, default=2)
    ms.add_argument("--vqa-stride", type=int, default=2, help="one robot VQA sample every N frames")
    de = dsub.add_parser(
        "default", help="the embedded default data (shapes VQA + StackCube/PickCube demos), cached"
    )
    de.add_argument("--out", default="data/default")
    de.add_argument("--workers", type=int, default=2)
    st = dsub.add_parser("stats", help="normalisation statistics of an episode shard set (into its manifest)")
    st.add_argument("dir")
    cf = dsub.add_parser(
        "cache-features",
        help="h^DE of every episode frame from a stage-1 checkpoint (stage 2's feature cache)",
    )
    cf.add_argument("--ckpt", required=True, help="stage-1 checkpoint (runs/de_sft/checkpoints/last.ckpt)")
    cf.add_argument(
        "--episodes",
        required=True,
        help="episode shard set, e.g. data/default/maniskill/PickCube-v1/episodes/train",
    )
    cf.add_argument("--out", required=True)
    cf.add_argument("--batch-size", type=int, default=64)
    ins = dsub.add_parser("inspect", help="print a shard set's manifest summary")
    ins.add_argument("dir")
    for sp in (pr, ll, ms, de, st, cf, ins):
        sp.set_defaults(func=cmd_data)
    return p


def _ckpt_arg(argv: list[str]) -> str | None:
    for i, a in enumerate(argv):
        if a.startswith("--ckpt_path="):
            return a.split("=", 1)[1]
        if a == "--ckpt_path" and i + 1 < len(argv):
            return argv[i + 1]
    return None


def _looks_corrupt(e: BaseException) -> bool:
    msg = str(e).lower()
    return any(k in msg for k in ("zip archive", "corrupt", "unpickling", "ran out of input", "truncated"))


def main(argv: list[str] | None = None) -> None:
    import torch

    # Denormal floats (they appear in optimiser / EMA state after some hundred steps) make CPU matmuls several
    # times slower; flush them to zero first thing, before torch starts its intra-op thread pool.
    torch.set_flush_denormal(True)
    explicit = argv is not None
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in LIGHTNING_SUBCOMMANDS:
        # From the console LightningCLI reads sys.argv itself (passing both makes it warn).
        try:
            lightning_cli(argv if explicit else None)
        except Exception as e:
            from omegaconf.errors import OmegaConfBaseException

            ckpt = _ckpt_arg(argv)
            if ckpt and isinstance(e, RuntimeError | EOFError) and _looks_corrupt(e):
                # LightningCLI reads the checkpoint's hyper-parameters itself, before any checkpoint IO of ours.
                raise RuntimeError(
                    f"cannot read the checkpoint {ckpt} ({e}); it is corrupt or truncated. Resume from an "
                    "earlier one (the checkpoint directory keeps the last ones) or start afresh."
                ) from e
            if not isinstance(e, OmegaConfBaseException):
                raise
            # An interpolation that cannot be resolved: say which, not a traceback from deep in omegaconf.
            print(f"motvla {argv[0]}: error in the configuration: {e}", file=sys.stderr)
            raise SystemExit(2) from None
        return
    ns = _parser().parse_args(argv)
    func: Callable | None = getattr(ns, "func", None)
    if func is None:
        _parser().print_help()
        raise SystemExit(2)
    func(ns)


if __name__ == "__main__":
    main()
