"""Does the model read the image? Held-out exact answers with each sample's own frames against the same prompts
with another sample's frames.

    python benchmarks/image_reliance.py --checkpoint runs/de_sft/checkpoints/last.ckpt
    python benchmarks/image_reliance.py --checkpoint runs/generalist_pretrain/checkpoints/last.ckpt \
        --stage generalist_pretrain --modes slow

Teacher-forced token accuracy credits every token an answer shares with its question's other answers ("The
gripper is ...", "Move ... the red cube."), so a model that never looks at the frame can score high on it. This
benchmark asks the question directly, on the held-out robot sets of the embedded default (per task, ``--n``
samples spread over the split):

- ``shapes``: the procedural shapes VQA (short answers; colours, shapes, counts of drawn shapes);
- ``scenes``: the robot-scene questions with a short answer (the fast-mode ones: gripper state, where a cube is
  relative to the gripper or the other cube, ...);
- ``motion``: the robot motion steps (which step of the task the frame shows).

For fast reasoning (the domain expert, one pass) and slow reasoning (the generalist, greedy dialogue) it prints the
exact-answer accuracy with the true frames, with the frames of another sample of the same set (a fixed
derangement), the fraction of answers that change between the two, and what an image-blind answerer gets: each
held-out prompt's most frequent answer in the training split (what a model that reads only the prompt learns
at best, up to prompts it has not seen). A model that reads the frame scores above that and loses accuracy when
the frames are swapped.
"""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import torch


def _samples(d: Path, fast_only: bool):
    from motvla.data.shards import read_vqa

    return [s for s in read_vqa(d) if not fast_only or s.mode == "fast"]


def _blind(train, prompts: list[str], targets: list[str]) -> float:
    """Held-out exact accuracy of the best image-blind answerer the training split gives: each prompt's most
    frequent training answer (a prompt the training split lacks: the most frequent training answer)."""
    by_prompt: dict[str, Counter] = defaultdict(Counter)
    for s in train:
        by_prompt[s.prompt][s.answer.strip()] += 1
    overall = Counter(s.answer.strip() for s in train).most_common(1)[0][0]
    guess = [by_prompt[p].most_common(1)[0][0] if p in by_prompt else overall for p in prompts]
    return float(np.mean([g == t for g, t in zip(guess, targets, strict=True)]))


def _answers(model, mode: str, prompts, images, max_new_tokens: int, batch: int = 32) -> list[str]:
    texts = []
    for i in range(0, len(prompts), batch):
        p, im = prompts[i : i + batch], images[i : i + batch]
        if mode == "fast":
            texts += model.fast_reason(p, im).text
        else:
            texts += model.slow_reason(p, im, max_new_tokens=max_new_tokens).text
    return [t.strip() for t in texts]


def main() -> None:
    from motvla.inference.checkpoints import load_stage1
    from motvla.model.vision import resize_image

    ap = argparse.ArgumentParser()
    ap.add_argument(
        "--checkpoint",
        "--ckpt",
        required=True,
        help="a stage-1 (or, with --stage generalist_pretrain, stage-0) checkpoint",
    )
    ap.add_argument("--stage", default="de_sft", choices=["de_sft", "generalist_pretrain"])
    ap.add_argument("--data", default="data/default/maniskill")
    ap.add_argument("--tasks", nargs="+", default=["PickCube-v1", "StackCube-v1"])
    ap.add_argument(
        "--sets", nargs="+", default=["shapes", "scenes", "motion"], choices=["shapes", "scenes", "motion"]
    )
    ap.add_argument("--modes", nargs="+", default=["fast", "slow"], choices=["fast", "slow"])
    ap.add_argument("--n", type=int, default=200, help="held-out samples per task and set")
    a = ap.parse_args()

    torch.manual_seed(0)
    model, meta = load_stage1(a.checkpoint, stage=a.stage)
    size = model.config.vision.image_size
    print(f"{a.checkpoint} (step {meta.get('global_step')}), frames at {size} px", flush=True)
    rows = []
    runs = [("-", "shapes")] if "shapes" in a.sets else []
    runs += [(task, name) for task in a.tasks for name in a.sets if name != "shapes"]
    for task, name in runs:
        if name == "shapes":
            d = Path(a.data).parent / "shapes"
        else:
            d = Path(a.data) / task / ("scenes" if name == "scenes" else "vqa")
        ss = _samples(d / "val", fast_only=name != "motion")
        ss = [ss[int(i)] for i in np.linspace(0, len(ss) - 1, min(a.n, len(ss)))]
        prompts = [s.prompt for s in ss]
        targets = [s.answer.strip() for s in ss]
        frames = [[resize_image(np.asarray(f), size) for f in s.images] for s in ss]
        perm = np.random.default_rng(0).permutation(len(ss))
        swapped = [None] * len(ss)
        for j, i in enumerate(perm):  # each sample gets the frames of the one half the set away from it
            swapped[i] = frames[perm[(j + len(ss) // 2) % len(ss)]]
        blind = _blind(_samples(d / "train", fast_only=name != "motion"), prompts, targets)
        longest = max(len(model.tokenizer(t)["input_ids"]) for t in targets) + 2
        for mode in a.modes:
            true = _answers(model, mode, prompts, frames, longest)
            other = _answers(model, mode, prompts, swapped, longest)
            acc = np.mean([p == t for p, t in zip(true, targets, strict=True)])
            acc_other = np.mean([p == t for p, t in zip(other, targets, strict=True)])
            changed = np.mean([p != q for p, q in zip(true, other, strict=True)])
            rows.append((task, name, mode, len(ss), acc, acc_other, changed, blind))
            print(
                f"  {task} {name} {mode}: {acc:.3f} / {acc_other:.3f} / {changed:.3f} / {blind:.3f}",
                flush=True,
            )
    print(f"\n{'task':<14}{'set':<8}{'mode':<6}{'n':>5}{'exact, own frames':>19}{'other frames':>14}"
          f"{'answers changed':>17}{'image-blind':>13}")  # fmt: skip
    for task, name, mode, n, acc, acc_other, changed, blind in rows:
        print(
            f"{task:<14}{name:<8}{mode:<6}{n:>5}{acc:>19.3f}{acc_other:>14.3f}{changed:>17.3f}{blind:>13.3f}"
        )


if __name__ == "__main__":
    main()
