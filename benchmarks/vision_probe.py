"""Can the miniature's vision tower learn to locate what the scene questions ask about? Held-out regression error of
the robot-scene quantities from the frames alone, by a tower trained from scratch on them, against a small CNN.

    python benchmarks/vision_probe.py [--data data/default/maniskill] [--steps 2000]
                                      [--configs debug patch4 64px wide cnn] [--checkpoint STAGE0.ckpt]

The question behind it: stage 0 trained with the auxiliary scene loss (``model.scene_loss_weight``) still answers
the scene questions without looking (``benchmarks/image_reliance.py``). This takes the language model out: the
vision tower and connector of the debug preset (transformers' SigLIP, from scratch) and the stage-0 scene head are
trained on the scene vectors of the demo frames (``motvla.data.scenes.scene_vector``, written from privileged
state; every distinct frame once), AdamW, batch 64, then scored on the validation demos' frames (other episodes).
Configurations:

- ``debug``: the debug preset's tower (32 px, patch 8: 16 tokens, width 32, 2 layers);
- ``patch4``: the same at patch 4 (64 tokens); ``64px``: 64 px frames at patch 8 (64 tokens);
- ``wide``: patch 4, width 96, 4 layers;
- ``cnn``: a three-layer CNN (32-64-64 channels, the one of ``benchmarks/phase_probe.py``) on the 32 px frames;
- with ``--checkpoint``: the scene head of a stage-0 checkpoint trained with the auxiliary loss, through its whole
  generalist (what stage 0 learned), not retrained.

Printed per configuration: the held-out mean absolute error of a few quantities (decimetres; the gap and heights
too; holding 0/1) beside the image-blind error (each quantity's training mean), and the seconds it took.
"""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path

import numpy as np
import torch

SHOWN = ("red cube - gripper x", "red cube - gripper y", "red cube - gripper z", "finger gap", "red cube height",
         "holding")  # fmt: skip
CONFIGS = {
    "debug": {},
    "patch4": {"patch_size": 4},
    "64px": {"image_size": 64},
    "wide": {
        "patch_size": 4,
        "hidden_size": 96,
        "intermediate_size": 192,
        "num_hidden_layers": 4,
        "num_attention_heads": 4,
    },
    "cnn": None,
}


def _frames(data: Path, split: str, size: int):
    """Every distinct frame of both tasks' scene shards (two questions share a frame) at ``size`` px, with its
    scene vector."""
    from motvla.data.shards import read_vqa
    from motvla.model.vision import preprocess_images, resize_image

    x, y, seen = [], [], set()
    for task in ("PickCube-v1", "StackCube-v1"):
        for s in read_vqa(data / task / "scenes" / split):
            frame = re.match(r".*-t\d{4}", s.key).group(0)  # scene-<episode>-tNNNN-<question kind>
            if frame in seen:
                continue
            if s.scene is None:
                raise SystemExit(f"{data / task / 'scenes' / split} has no scene vectors: rewrite it with "
                                 "`motvla data scenes` (this version writes them)")  # fmt: skip
            seen.add(frame)
            x.append(resize_image(s.images[0], size))
            y.append(s.scene)
    return preprocess_images(x, size), torch.from_numpy(np.stack(y))


def _errors(pred: torch.Tensor, y: torch.Tensor, mean: torch.Tensor) -> list[tuple[float, float]]:
    from motvla.data.scenes import SCENE_FIELDS

    out = []
    for f in SHOWN:
        j = SCENE_FIELDS.index(f)
        have = ~torch.isnan(y[:, j])
        out.append(
            (float((pred[have, j] - y[have, j]).abs().mean()), float((mean[j] - y[have, j]).abs().mean()))
        )
    return out


def _masked_mse(p: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    have = ~torch.isnan(y)
    e = torch.where(have, p - torch.nan_to_num(y), torch.zeros_like(p))
    return e.square().sum() / have.sum()


def main() -> None:
    from torch import nn

    from motvla.data.scenes import SCENE_FIELDS
    from motvla.train.generalist import GeneralistPretrain, SceneHead

    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="data/default/maniskill")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument(
        "--checkpoint",
        "--ckpt",
        default=None,
        help="a stage-0 checkpoint trained with model.scene_loss_weight > 0",
    )
    a = ap.parse_args()
    data = Path(a.data)
    rows = []
    for name in a.configs:
        torch.manual_seed(0)
        over = CONFIGS[name]
        size = (over or {}).get("image_size", 32)
        xt, yt = _frames(data, "train", size)
        xv, yv = _frames(data, "val", size)
        if over is None:
            net = nn.Sequential(
                nn.Conv2d(3, 32, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
                nn.Conv2d(32, 64, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
                nn.Conv2d(64, 64, 3, padding=1), nn.ReLU(), nn.AdaptiveAvgPool2d(4), nn.Flatten(),
                nn.Linear(1024, 128), nn.ReLU(), nn.Linear(128, len(SCENE_FIELDS)),
            )  # fmt: skip
            fwd, params = net, list(net.parameters())
        else:
            m = GeneralistPretrain(model_overrides={"vision": over} if over else None, scene_loss_weight=1.0)
            m.configure_model()
            c = m.model.config
            head = SceneHead(c.hidden_size, c.num_attention_heads, len(SCENE_FIELDS))
            tower = m.model.vision  # SigLIP and the connector: tokens in the language model's width

            def fwd(x, tower=tower, head=head):
                tok = tower(x)
                return head(tok, torch.ones(tok.shape[:2], dtype=torch.bool))

            params = [*tower.parameters(), *head.parameters()]
        opt = torch.optim.AdamW(params, lr=a.lr)
        t0 = time.time()
        for _ in range(a.steps):
            idx = torch.randint(len(xt), (64,))
            loss = _masked_mse(fwd(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            pred = torch.cat([fwd(xv[i : i + 256]) for i in range(0, len(xv), 256)])
        rows.append((name, len(xt), time.time() - t0, _errors(pred, yv, torch.nanmean(yt, 0))))
        print(f"  {name}: {rows[-1][2]:.0f} s", flush=True)
    if a.checkpoint:
        rows.append(_stage0_head(a.checkpoint, data))
    head = "| configuration | train frames | s | " + " | ".join(SHOWN) + " |"
    print("\nheld-out mean absolute error, trained / image-blind (decimetres; holding 0-1)\n")
    print(head)
    print("|" + "---|" * (3 + len(SHOWN)))
    for name, n, s, errs in rows:
        print(f"| {name} | {n} | {s:.0f} | " + " | ".join(f"{e:.2f} / {b:.2f}" for e, b in errs) + " |")


def _stage0_head(ckpt: str, data: Path):
    """The scene head of a stage-0 checkpoint through its generalist (the prompt: the scene frame alone)."""
    from motvla.data import Source, VQADataModule
    from motvla.inference.checkpoint_files import read_checkpoint
    from motvla.train.generalist import GeneralistPretrain

    ck = read_checkpoint(ckpt)  # the safe reader: a crafted checkpoint runs nothing
    hp = ck["hyper_parameters"]
    if not hp.get("scene_loss_weight"):
        raise SystemExit(f"{ckpt} was trained without the auxiliary scene loss: it has no scene head")
    args = GeneralistPretrain.__init__.__code__.co_varnames
    m = GeneralistPretrain(**{k: v for k, v in hp.items() if k in args})
    m.configure_model()
    full = {f"model.{k}": v for k, v in m.model.state_dict().items()}
    full.update(ck["state_dict"])
    m.load_state_dict(full)
    m.eval()
    preds, ys = [], []
    t0 = time.time()
    for task in ("PickCube-v1", "StackCube-v1"):
        d = data / task / "scenes"
        dm = VQADataModule(train=[Source(str(d / "train"))], val=[Source(str(d / "val"))], num_workers=0,
                           answer_mode="slow", val_batch_size=64, image_size=m.model.config.vision.image_size,
                           num_image_tokens=m.model.config.vision.num_image_tokens, num_queries=m.model.config.num_queries,
                           state_dim=0)  # fmt: skip
        dm.setup("fit")
        with torch.no_grad():
            for b in dm.val_dataloader():
                b = {k: torch.as_tensor(v) if hasattr(v, "dtype") else v for k, v in b.items()}
                preds.append(
                    m.scene_head(m._generalist_hidden(b), b["input_ids"] == m.model.image_token_id).float()
                )
                ys.append(b["scene"])
    _, yt = _frames(data, "train", 32)
    return (f"stage-0 head ({Path(ckpt).name}, step {ck.get('global_step')})", len(yt), time.time() - t0,
            _errors(torch.cat(preds), torch.cat(ys), torch.nanmean(yt, 0)))  # fmt: skip


if __name__ == "__main__":
    main()
