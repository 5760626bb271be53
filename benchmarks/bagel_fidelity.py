"""How closely ``MoTVLA.from_bagel`` computes what BAGEL computes, on a tiny checkpoint in BAGEL's own layout.

The reference is ``tests/helpers/bagel_reference.py`` (BAGEL's forward written from its modeling code, fp32).
Printed, for a text prompt and an image prompt in BAGEL's chat format (images first, then
``<|im_start|>{prompt}<|im_end|>``, decoding from ``<|im_start|>``):

- the image tokens' relative error (max |ours - BAGEL| / max |BAGEL|);
- whether motvla's prompt tokens equal BAGEL's, and the max |logit difference| of the next-token logits
  (the last prompt position, the distribution the answer is drawn from; the logits span about +-20);
- how many of 8 greedy tokens agree;
- the expert path: max |h^DE difference| against BAGEL's MoT forward with the queries as generation tokens.

    .venv/bin/python benchmarks/bagel_fidelity.py

``--loadable-by-old`` rewrites the two config fields an older motvla refused (``vit_config.json``'s layer
count, ``llm_config.json``'s ``qk_norm``) so that it loads; run it with ``PYTHONPATH=<old checkout>/src`` to
measure the older loader on the same weights.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "helpers"))
import bagel_reference as ref

from motvla import MoTVLA
from motvla.model.prompting import load_tokenizer

PROMPT = "What colour is the cube on the left?"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--image-size", type=int, default=24, help="input side (0: the loader's default, no override)"
    )
    ap.add_argument("--loadable-by-old", action="store_true")
    args = ap.parse_args()
    torch.manual_seed(0)
    tok = load_tokenizer()
    c = ref.TinyBagel()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        sd = ref.write_checkpoint(d, c, tok)
        if args.loadable_by_old:
            vit = json.loads((d / "vit_config.json").read_text())
            (d / "vit_config.json").write_text(json.dumps({**vit, "num_hidden_layers": c.vit_layers}))
            llm = json.loads((d / "llm_config.json").read_text())
            (d / "llm_config.json").write_text(json.dumps({**llm, "qk_norm": True, "rope_theta": c.theta}))
        try:
            over = {"vision": {"image_size": args.image_size}} if args.image_size else {}
            model = MoTVLA.from_bagel(d, **over).eval()
        except Exception as e:
            print(f"from_bagel fails: {type(e).__name__}: {str(e)[:300]}")
            return
        size = model.config.vision.image_size
        print(f"input {size}x{size} px, {model.config.vision.num_image_tokens} image tokens")
        g = torch.Generator().manual_seed(0)
        img = torch.rand(3, size, size, generator=g)
        norm = (img - 0.5) / 0.5
        with torch.no_grad():
            ours = model.vision(model.vision.preprocess([img]))[0]
        want = ref.image_tokens(sd, c, norm)
        print(f"image tokens: relative error {float((ours - want).abs().max() / want.abs().max()):.2e}")
        for name, images in (("text prompt", []), ("image prompt", [img])):
            ids, layout, pv = model.encode(PROMPT, images or None)
            with torch.no_grad():
                got = model.generalist_logits(ids, layout, pv)[0, -1]
            splits, want_ids, nxt = ref.chat_splits(sd, c, tok, PROMPT, [norm] if images else [])
            want_logits = ref.logits(sd, ref.llm_hidden(sd, c, splits))[-1]
            pad = model.prompts.image_pad
            same = [(-1 if t == pad else t) for t in ids[0].tolist()] == want_ids
            ours_greedy = model.slow_reason(
                PROMPT, images=images or None, max_new_tokens=8, stop_at_eos=False
            )
            agree = sum(
                a == b
                for a, b in zip(ours_greedy.token_ids[0], ref.greedy(sd, c, splits, nxt, 8), strict=False)
            )
            print(
                f"{name}: tokens equal BAGEL's: {same} ({ids.shape[1]} vs {len(want_ids)}); next-token logits max "
                f"|diff| {float((got - want_logits).abs().max()):.2e}; greedy tokens agreeing {agree}/8"
            )
        ids, layout, pv = model.encode(PROMPT, [img])
        with torch.no_grad():
            fast = model(ids, layout, pv)
        moe = dict(sd)
        lm = "language_model.model."
        for i in range(c.layers):  # the freshly mirrored expert = the understanding weights
            for k in [k for k in sd if k.startswith(f"{lm}layers.{i}.") and "_moe_gen" in k]:
                moe[k] = sd[k.replace("_moe_gen", "")]
        moe[lm + "norm_moe_gen.weight"] = sd[lm + "norm.weight"]
        splits, _, nxt = ref.chat_splits(moe, c, tok, PROMPT, [norm])
        Q = model.config.num_queries
        splits.append(ref.Split(model.queries.detach(), list(range(nxt, nxt + Q)), "full", gen=True))
        hidden = ref.llm_hidden(moe, c, splits)[-Q:]
        print(
            f"expert path (image prompt): h^DE max |diff| {float((fast.hidden[0] - hidden).abs().max()):.2e}"
        )


if __name__ == "__main__":
    main()
