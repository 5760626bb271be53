"""How well can a motion step be told from what stage 1 sees? Held-out accuracy of simple classifiers.

    python benchmarks/phase_probe.py [--data data/default/maniskill] [--tasks PickCube-v1 StackCube-v1]
                                     [--size 32] [--checkpoint runs/de_sft/checkpoints/last.ckpt]
                                     [--stage generalist_pretrain] [--skip_cnn]

For each task, on the robot VQA shards (train -> val, disjoint demo seeds), the motion-step label of a
frame is predicted by classifiers trained here:

- ``cnn on frames``: a small CNN on the frames at the vision encoder's resolution (what a vision tower
  that learned this domain could carry; the ceiling of the image path, near enough);
- ``frozen tower + attention pooling``: learnable queries attending over the frozen vision tower's tokens
  (its connector output, what the generalist and the expert read) of the debug preset, or of the
  stage-1 checkpoint given with ``--checkpoint``;
- ``mlp on robot state``: the 25-d robot state of the same frames (joint positions, velocities, TCP pose).

Stage 1's token accuracy on the robot sources cannot exceed what its image path carries; the table says
where that limit is. The classifiers are deterministic (seed 0) but small: read the figures to +-2 points.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _vqa(d: Path):
    from motvla.data.shards import read_vqa

    frames, labels, keys = [], [], []
    for s in read_vqa(d):
        frames.append(np.asarray(s.images[0]))
        labels.append(s.answer)
        keys.append(s.key)
    return np.stack(frames), labels, keys


def _states(ep_dir: Path, keys: list[str]) -> np.ndarray:
    from motvla.data.shards import read_episodes

    by_key = {ep.key: ep.state for ep in read_episodes(ep_dir, load_rgb=False)}
    out = []
    for k in keys:  # "<episode key>-t0012"
        ep, t = k.rsplit("-t", 1)
        out.append(by_key[ep][int(t)])
    return np.stack(out)


def _fit(net, xt, yt, xv, yv, epochs: int, batch: int = 64) -> tuple[float, float]:
    import torch

    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=0.01)
    for _ in range(epochs):
        perm = torch.randperm(len(xt))
        for i in range(0, len(xt), batch):
            idx = perm[i : i + batch]
            loss = torch.nn.functional.cross_entropy(net(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    net.eval()
    with torch.no_grad():
        return (net(xt).argmax(1) == yt).float().mean().item(), (
            net(xv).argmax(1) == yv
        ).float().mean().item()


def main() -> None:
    import torch
    from torch import nn

    from motvla.model.vision import preprocess_images, resize_image

    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="data/default/maniskill")
    ap.add_argument("--tasks", nargs="+", default=["PickCube-v1", "StackCube-v1"])
    ap.add_argument("--size", type=int, default=None, help="the CNN's frame size (default: the backbone's)")
    ap.add_argument(
        "--checkpoint",
        "--ckpt",
        default=None,
        help="a stage-1 checkpoint (default: the debug preset, seed 0)",
    )
    ap.add_argument("--stage", default="de_sft", choices=["de_sft", "generalist_pretrain"],
                    help="the checkpoint's stage (generalist_pretrain: a stage-0 checkpoint's tower)")  # fmt: skip
    ap.add_argument("--skip_cnn", action="store_true", help="only the tower's and the state's classifiers")
    ap.add_argument("--epochs", type=int, default=30)
    a = ap.parse_args()

    torch.manual_seed(0)
    if a.checkpoint:
        from motvla.inference.checkpoints import load_stage1

        model, _ = load_stage1(a.checkpoint, stage=a.stage)
    else:
        from motvla.train.de_sft import DomainExpertSFT

        m = DomainExpertSFT(preset="debug")
        m.configure_model()
        model = m.model.eval()
    tower_size = model.config.vision.image_size  # the tower reads frames at its own resolution
    size = a.size or tower_size

    class AttnPool(nn.Module):
        def __init__(self, d: int, k: int, q: int = 4) -> None:
            super().__init__()
            self.q = nn.Parameter(torch.randn(q, d) * 0.1)
            self.kp, self.vp = nn.Linear(d, d), nn.Linear(d, d)
            self.out = nn.Sequential(nn.Linear(q * d, 128), nn.ReLU(), nn.Linear(128, k))

        def forward(self, x):
            att = torch.softmax(torch.einsum("qd,npd->nqp", self.q, self.kp(x)) / x.shape[-1] ** 0.5, -1)
            return self.out(torch.einsum("nqp,npd->nqd", att, self.vp(x)).flatten(1))

    def cnn(k: int):
        return nn.Sequential(
            nn.Conv2d(3, 32, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(32, 64, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(64, 64, 3, padding=1), nn.ReLU(), nn.AdaptiveAvgPool2d(4), nn.Flatten(),
            nn.Linear(1024, 128), nn.ReLU(), nn.Linear(128, k),
        )  # fmt: skip

    rows = []

    def add(row):
        rows.append(row)
        print("  " + "  ".join(f"{x:.3f}" if isinstance(x, float) else str(x) for x in row), flush=True)

    for task in a.tasks:
        root = Path(a.data) / task
        (ft, lt, kt), (fv, lv, kv) = _vqa(root / "vqa" / "train"), _vqa(root / "vqa" / "val")
        classes = sorted(set(lt))
        yt = torch.tensor([classes.index(x) for x in lt])
        yv = torch.tensor([classes.index(x) for x in lv])
        px = {s: torch.stack([torch.from_numpy(np.array(resize_image(f, size))) for f in fr]).permute(0, 3, 1, 2).float() / 255
              for s, fr in (("t", ft), ("v", fv))}  # fmt: skip
        torch.manual_seed(0)
        if not a.skip_cnn:
            add(
                (
                    task,
                    f"cnn on {size} px frames",
                    *_fit(cnn(len(classes)), px["t"], yt, px["v"], yv, a.epochs),
                )
            )
        with torch.no_grad():
            tok = {
                s: torch.cat([model.vision(preprocess_images([resize_image(f, tower_size) for f in fr[i : i + 128]], tower_size))
                              for i in range(0, len(fr), 128)]).float()
                for s, fr in (("t", ft), ("v", fv))
            }  # fmt: skip
        mu, sd = tok["t"].mean((0, 1)), tok["t"].std((0, 1)) + 1e-6
        torch.manual_seed(0)
        net = AttnPool(tok["t"].shape[-1], len(classes))
        add(
            (
                task,
                f"frozen tower ({tower_size} px) + attention pooling",
                *_fit(net, (tok["t"] - mu) / sd, yt, (tok["v"] - mu) / sd, yv, 2 * a.epochs),
            )
        )
        st, sv = (
            torch.from_numpy(_states(root / "episodes" / s, k)) for s, k in (("train", kt), ("val", kv))
        )
        mu, sd = st.mean(0), st.std(0) + 1e-6
        torch.manual_seed(0)
        mlp = nn.Sequential(
            nn.Linear(st.shape[1], 128),
            nn.ReLU(),
            nn.Linear(128, 128),
            nn.ReLU(),
            nn.Linear(128, len(classes)),
        )
        add((task, "mlp on robot state", *_fit(mlp, (st - mu) / sd, yt, (sv - mu) / sd, yv, 6 * a.epochs)))
        majority = max(lv.count(c) for c in classes) / len(lv)
        add((task, "majority class", float("nan"), majority))
        print(f"{task}: {len(lt)} train / {len(lv)} val frames, {len(classes)} motion steps", flush=True)
    print(f"\n{'task':<16}{'classifier':<36}{'train acc':>10}{'val acc':>10}")
    for task, name, tr, va in rows:
        print(f"{task:<16}{name:<36}{tr:>10.3f}{va:>10.3f}")


if __name__ == "__main__":
    main()
