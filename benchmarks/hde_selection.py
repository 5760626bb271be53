"""Can the action expert choose between two objects by h^DE? Cross-attention only, cross-attention plus the global
(adaLN) h^DE path, and object tokens (the state split into one token per object), on a synthetic selection task
shaped like PickCubeChoice-v1, and the target token, where the words pick one object whose state becomes a token.

    python benchmarks/hde_selection.py            # cross and global, 2,000 steps each, about 6 min on 2 CPU cores
    python benchmarks/hde_selection.py --variants objects,objects_global --steps 1500
    python benchmarks/hde_selection.py --variants select --steps 1000

The task: the state window holds two objects' positions in fixed slots (as the choice task's privileged state
holds the red then the blue cube) and nothing of which is the target; h^DE is 16 query tokens that are the same
for both targets up to noise except one query, which differs by a class vector (the measured stage-1 expert on
the choice task: class means 0.21 apart per element against a within-class spread of 0.09, in one query). The
action chunk moves from the origin to the named object's position. A policy that ignores h^DE can do no better
than choosing at random (or averaging the two, which misses both).

For each variant it trains the real ``ActionExpert`` (the shipped stage file's width, depth and DDPM settings)
with the stage's epsilon loss and prints, at each checkpoint step, on held-out samples sampled with DDIM:
``follows`` (the chunk ends nearer the named object than the other), ``err`` (its mean distance to the named
object, in the positions' units; the objects are about 0.9 apart on average) and the seconds so far.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F

from motvla.model.action_expert import ActionExpert, ActionExpertConfig
from motvla.model.diffusion import denoise, sample_scheduler, scheduler_config, train_scheduler

Q, D, H_I, H_A, D_S, D_A = 16, 64, 5, 16, 12, 4


def make_task(seed: int):
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(Q, D, generator=g)
    cls = torch.randn(D, generator=g) * 0.105  # +-0.105: the class means 0.21 apart per element

    def sample(n: int, g: torch.Generator):
        target = torch.randint(0, 2, (n,), generator=g)
        objs = torch.rand(n, 2, 3, generator=g) * 2 - 1  # two objects' xyz
        state = torch.zeros(n, H_I, D_S)
        state[:, :, :6] = objs.flatten(1)[:, None]
        state[:, :, 6:] = torch.randn(n, 1, D_S - 6, generator=g) * 0.5  # the robot's own (irrelevant here)
        hde = base + torch.randn(n, Q, D, generator=g) * 0.09
        hde[:, 3] += torch.where(target[:, None] == 1, cls, -cls)
        goal = objs[torch.arange(n), target]
        frac = torch.linspace(1 / H_A, 1, H_A)[None, :, None]
        actions = torch.zeros(n, H_A, D_A)
        actions[..., :3] = frac * goal[:, None]
        actions[..., 3] = 1.0
        return state, hde, actions.clamp(-1, 1), objs, target

    return sample


@torch.no_grad()
def evaluate(expert: ActionExpert, sched_cfg: dict, data) -> tuple[float, float]:
    state, hde, _, objs, target = data
    expert.eval()
    cond, mask = expert.encode_condition(state, hde=hde)
    chunk = denoise(
        expert, sample_scheduler(sched_cfg, "ddim", 10), cond, mask, torch.Generator().manual_seed(0)
    )
    expert.train()
    end = chunk[:, -1, :3]
    n = torch.arange(len(target))
    d_named = (end - objs[n, target]).norm(dim=-1)
    d_other = (end - objs[n, 1 - target]).norm(dim=-1)
    return (d_named < d_other).float().mean().item(), d_named.mean().item()


VARIANTS = {
    "cross": "cross-attention only",
    "global": "cross-attention + global",
    "objects": "object tokens",
    "objects_global": "object tokens + global",
    "select": "target token (words pick)",
}
"""``objects``: the state window split into one token per object and one for the robot (``state_split``), so that
attention can pick the named object's token; ``global``: h^DE also pooled into the adaLN modulation; ``select``: object
tokens plus the target token (``target_parts``): the pooled h^DE picks one object, whose state becomes one more token."""


def run(variant: str, steps: int, report: list[int], seed: int) -> None:
    hde_global = variant.endswith("global")
    torch.manual_seed(seed)
    sample = make_task(seed)
    held = sample(512, torch.Generator().manual_seed(seed + 1))
    g = torch.Generator().manual_seed(seed + 2)
    cfg = ActionExpertConfig(
        action_dim=D_A,
        state_dim=D_S,
        hde_dim=D,
        num_queries=Q,
        use_images=False,
        width=128,
        depth=4,
        heads=4,
        hde_global=hde_global,
        state_split=[3, 3, D_S - 6] if variant.startswith(("objects", "select")) else None,
        target_parts=[0, 1] if variant == "select" else None,
    )
    expert = ActionExpert(cfg)
    sched_cfg = scheduler_config(100, "squaredcos_cap_v2", "epsilon")
    noise_sched = train_scheduler(sched_cfg)
    opt = torch.optim.AdamW(expert.parameters(), lr=3e-4, weight_decay=1e-6)
    t0 = time.perf_counter()
    for step in range(1, steps + 1):
        state, hde, actions, _, _ = sample(64, g)
        noise = torch.randn(actions.shape, generator=g)
        k = torch.randint(0, 100, (64,), generator=g)
        pred = expert(noise_sched.add_noise(actions, noise, k), k, state=state, hde=hde)
        loss = F.mse_loss(pred, noise)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(expert.parameters(), 1.0)
        opt.step()
        if step in report:
            follows, err = evaluate(expert, sched_cfg, held)
            name = VARIANTS[variant]
            print(
                f"{name:26s} step {step:5d}  loss {loss.item():.4f}  follows {follows:.3f}  err {err:.3f}  "
                f"{time.perf_counter() - t0:5.0f} s",
                flush=True,
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variants", default="cross,global", help=f"comma-separated, of {', '.join(VARIANTS)}")
    a = ap.parse_args()
    torch.set_flush_denormal(True)  # as stage 2 does: denormals make CPU matmuls several times slower
    report = sorted({s for s in (250, 500, 1000, 1500, 2000, 3000, 4000, a.steps) if s <= a.steps})
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; chance: follows 0.5")
    for v in a.variants.split(","):
        if v not in VARIANTS:
            raise SystemExit(f"unknown variant {v!r}; the variants: {', '.join(VARIANTS)}")
        run(v, a.steps, report, a.seed)


if __name__ == "__main__":
    main()
