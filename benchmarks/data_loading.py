"""Loader throughput beside the raw tar read rate of the same shards (the ceiling), and the step it feeds.

    python benchmarks/data_loading.py [--workers 2] [--vqa 3000] [--episodes 60]

Writes a procedural VQA shard set (32 px scenes: written at the debug encoder's resolution, as
``motvla data procedural --image-size`` should be; ``--vqa-size 64`` makes the loader resize too)
and a synthetic episode set (64 px frames) to a temporary directory, then measures with the same
number of dataloader workers:

- raw: samples/s of plain ``tarfile_to_samples`` over the shards (no decoding) — the ceiling;
- the VQA loader (decode, chat template, tokenise, resize, collate) in samples/s;
- the episode loader (decode, normalise, cut H_I=5 / H_A=16 windows, collate) in windows/s;
- a stage-1 training step on the debug preset (fast path, expert + queries trainable, AdamW) in
  samples/s, to show whether the loader outpaces it.

Goal: the VQA loader reaches at least half of the raw rate, and the loaders outpace the steps.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np
import torch
import webdataset as wds
from torch.utils.data import DataLoader

from motvla.data import Episode, EpisodeDataModule, Source, VQADataModule, compute_episode_stats, write_shards
from motvla.data.formats import EPISODE_FORMAT, VQA_FORMAT
from motvla.data.procedural import procedural_sample
from motvla.data.shards import shard_urls


def _episode(i: int, T: int = 100, hw: int = 64) -> Episode:
    rng = np.random.default_rng(i)
    return Episode(
        key=f"ep-{i:05d}",
        rgb=rng.integers(0, 255, (T, hw, hw, 3), dtype=np.uint8),
        state=rng.normal(size=(T, 9)).astype(np.float32),
        actions=rng.normal(size=(T, 4)).astype(np.float32),
        step=np.sort(rng.integers(0, 4, T)),
        step_texts=[
            "Move toward the red cube.",
            "Pick up the red cube.",
            "Move it to the green cube.",
            "Stack it.",
        ],
        task_prompts=["Stack the red cube on the green cube."],
        env_id="StackCube-v1",
        control_mode="pd_ee_delta_pos",
        seed=i,
        success=True,
    )


def _rate(make_loader, count, repeats: int = 3) -> float:
    """Best of ``repeats`` full passes (items/s), worker start-up excluded: the machine is shared, so the
    best pass is the least disturbed one."""
    best = 0.0
    for _ in range(repeats):
        it = iter(make_loader())
        next(it)
        n = 0
        t = time.perf_counter()
        for b in it:
            n += count(b)
        best = max(best, n / (time.perf_counter() - t))
    return best


def _as_list(samples):
    return samples


def _raw_loader(urls, workers, batch_size):
    """The same shards, workers and batching as the loaders, but no decoding: raw member bytes."""
    pipe = wds.DataPipeline(wds.SimpleShardList(urls), wds.split_by_worker, wds.tarfile_to_samples())
    return DataLoader(pipe, batch_size=batch_size, num_workers=workers, collate_fn=_as_list)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--vqa", type=int, default=3000)
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--vqa-size", type=int, default=32, help="resolution the VQA scenes are written at")
    args = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="motvla-bench-")
    t = time.perf_counter()
    write_shards(
        f"{tmp}/vqa",
        lambda i: procedural_sample(i, image_size=args.vqa_size),
        args.vqa,
        fmt=VQA_FORMAT,
        samples_per_shard=250,
        progress=False,
    )
    write_shards(
        f"{tmp}/ep", _episode, args.episodes, fmt=EPISODE_FORMAT, samples_per_shard=10, progress=False
    )
    compute_episode_stats(f"{tmp}/ep", progress=False)
    print(
        f"wrote {args.vqa} VQA samples and {args.episodes} episodes x 100 frames in {time.perf_counter() - t:.1f}s"
    )

    vqa_urls = shard_urls(f"{tmp}/vqa")
    raw_vqa = _rate(lambda: _raw_loader(vqa_urls, args.workers, args.batch_size), len)
    raw_one = _rate(
        lambda: wds.DataPipeline(wds.SimpleShardList(vqa_urls), wds.tarfile_to_samples()), lambda b: 1
    )
    vqa = VQADataModule(
        train=[Source(f"{tmp}/vqa")],
        batch_size=args.batch_size,
        num_workers=args.workers,
        resample=False,
        samples_per_epoch=None,
    )
    vqa.setup()
    vqa_rate = _rate(vqa.train_dataloader, lambda b: len(b["key"]))

    ep_urls = shard_urls(f"{tmp}/ep")
    raw_ep = _rate(lambda: _raw_loader(ep_urls, args.workers, 4), len)
    ep = EpisodeDataModule(
        train=f"{tmp}/ep", batch_size=64, num_workers=args.workers, resample=False, samples_per_epoch=None
    )
    ep.setup()
    ep_rate = _rate(ep.train_dataloader, lambda b: len(b["key"]))

    # Stage-1 step (the fast path with the expert + queries trainable) on a batch from the loader.
    from motvla import MoTVLA
    from motvla.data.vqa import batch_layout
    from motvla.train.freezing import set_trainable

    torch.manual_seed(0)
    model = MoTVLA.from_preset("debug")
    names = set(set_trainable(model, ["expert", "queries"]))
    params = [p for n, p in model.named_parameters() if n in names]
    opt = torch.optim.AdamW(params, lr=1e-4)
    batch = next(iter(vqa.train_dataloader()))

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(batch["input_ids"], batch_layout(batch), batch["pixel_values"])
        loss = torch.nn.functional.cross_entropy(
            out.logits.float().flatten(0, 1), batch["query_targets"].flatten(), ignore_index=-100
        )
        loss.backward()
        opt.step()
        opt.zero_grad()

    for _ in range(3):
        step()
    n = 20
    t = time.perf_counter()
    for _ in range(n):
        step()
    step_rate = n * args.batch_size / (time.perf_counter() - t)

    # Stage-2 step: the visual variant's action expert (stages/ae_dp.yaml sizes: 5 frames of 64 px, width 128,
    # depth 4), DDPM noise + epsilon loss, AdamW, fp32 (faster than bf16 autocast for it on CPU), on a loader batch.
    from diffusers import DDPMScheduler

    from motvla.model.action_expert import ActionExpert, ActionExpertConfig

    torch.set_flush_denormal(True)
    eb = next(iter(ep.train_dataloader()))
    expert = ActionExpert(
        ActionExpertConfig(
            action_dim=4, state_dim=9, use_images=True, width=128, depth=4, heads=4, image_size=64
        )
    )
    opt2 = torch.optim.AdamW(expert.parameters(), lr=3e-4)
    sched = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2")

    def step2():
        a = eb["actions"].float()
        noise = torch.randn_like(a)
        k = torch.randint(0, 100, (a.shape[0],))
        cond, mask = expert.encode_condition(eb["state"], eb["rgb"])
        loss = torch.nn.functional.mse_loss(expert(sched.add_noise(a, noise, k), k, cond, mask), noise)
        loss.backward()
        opt2.step()
        opt2.zero_grad()

    for _ in range(2):
        step2()
    t = time.perf_counter()
    for _ in range(5):
        step2()
    step2_rate = 5 * len(eb["key"]) / (time.perf_counter() - t)

    print(
        f"dataloader workers: {args.workers} | torch threads in the main process: {torch.get_num_threads()}"
    )
    print(f"{'what':<44}{'rate':>14}")
    print(f"{'raw tar read, VQA shards, one process':<44}{raw_one:>10.0f} s/s")
    print(f"{'raw tar read, VQA shards, workers':<44}{raw_vqa:>10.0f} s/s   (the ceiling)")
    print(
        f"{'VQA loader (tokenise, resize, collate)':<44}{vqa_rate:>10.0f} s/s   {vqa_rate / raw_vqa:.2f}x raw"
    )
    print(f"{'stage-1 step, debug preset, batch ' + str(args.batch_size):<44}{step_rate:>10.0f} s/s")
    print(f"{'raw tar read, episode shards':<44}{raw_ep:>10.1f} ep/s  = {raw_ep * 100:.0f} frames/s")
    print(f"{'episode loader (H_I=5, H_A=16 windows)':<44}{ep_rate:>10.0f} windows/s")
    print(
        f"{'stage-2 step, visual action expert, batch ' + str(len(eb['key'])):<44}{step2_rate:>10.0f} windows/s"
    )
    ok1 = vqa_rate >= 0.5 * raw_vqa
    ok2 = vqa_rate > step_rate
    ok3 = ep_rate > step2_rate
    print(
        f"VQA loader >= 0.5x raw: {'PASS' if ok1 else 'FAIL'}; VQA loader outpaces stage-1 step: {'PASS' if ok2 else 'FAIL'}; "
        f"episode loader outpaces stage-2 step: {'PASS' if ok3 else 'FAIL'}"
    )


if __name__ == "__main__":
    main()
