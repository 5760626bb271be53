"""Attention that compiles a bounded number of times (#35 item 3): stage-1 batches padded to length buckets, so the
compiled flex kernel meets a few sequence lengths (one graph each), not one per batch; compiled flex equals SDPA."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from motvla.data.vqa_batch import auto_buckets, bucket_length, collate_vqa


def test_a_batch_is_padded_to_the_first_bucket_that_holds_it():
    assert [bucket_length(n, [64, 128, 256]) for n in (1, 64, 65, 200, 256)] == [64, 64, 128, 256, 256]
    assert (
        bucket_length(300, [64, 128, 256]) == 300
    )  # past the last edge: its own length (max_tokens bounds it)
    assert bucket_length(37, None) == 37
    assert auto_buckets(512) == [64, 128, 256, 512] and auto_buckets(600) == [64, 128, 256, 512, 600]


def test_the_data_module_buckets_where_the_model_compiles_attention():
    """``length_buckets: auto`` pads to powers of two where the model compiles attention (here: flex with
    ``compile_attention`` on the CPU), not where attention runs eager (SDPA on a CPU: padding would only cost)."""
    from motvla.core.errors import ConfigError
    from motvla.data import Source, VQADataModule
    from motvla.model.config import preset

    def buckets(config, spec="auto"):
        dm = VQADataModule([Source("unused")], max_tokens=512, length_buckets=spec)
        dm.use_backbone(config)
        return dm.buckets()

    assert buckets(preset("debug")) is None
    assert buckets(preset("debug", attn_backend="flex")) is None  # eager flex: nothing to compile
    assert buckets(preset("debug", attn_backend="flex", compile_attention=True)) == [64, 128, 256, 512]
    assert buckets(preset("debug"), [256, 96]) == [96, 256] and buckets(preset("debug"), None) is None
    with pytest.raises(ConfigError, match="length_buckets must be lengths >= 1"):
        VQADataModule([Source("unused")], length_buckets=[0, 64])


def _samples(n: int, seed: int = 0):
    """``n`` encoded procedural VQA samples whose prompts grow by 0-60 words (rows of about 40 to 120 tokens)."""
    import random

    from motvla.data.procedural import procedural_sample
    from motvla.data.vqa import VQAEncoder
    from motvla.model.prompting import load_tokenizer

    enc = VQAEncoder(
        load_tokenizer(), image_size=32, num_image_tokens=16, num_queries=16, max_tokens=512, state_dim=0
    )
    rng = random.Random(seed)
    out = []
    for i in range(n):
        s = procedural_sample(i, split="train", image_size=32)
        s = dataclasses.replace(s, prompt=s.prompt + " please" * rng.randrange(0, 60))
        out.append(enc(s.to_wds()))
    return out, enc.prompts.pad_id


def _row(s) -> int:
    """A sample's row length: its prompt, and a slow sample's answer (its labels) after it."""
    return len(s["enc"].ids) + (0 if s["mode"] == "fast" else len(s["answer_ids"]))


def test_padding_to_a_bucket_changes_no_output():
    """Left padding is masked: a row's fast-reasoning hidden states are the same padded to its batch's longest row
    or to a bucket edge (SDPA, fp32)."""
    from motvla.data.pipeline import to_torch
    from motvla.data.vqa import batch_layout
    from motvla.model import MoTVLA

    torch.manual_seed(0)
    model = MoTVLA.from_preset("debug").eval()
    samples, pad = _samples(4)
    outs = []
    for buckets in (None, [256]):
        b = to_torch(collate_vqa(samples, pad, buckets))
        assert b["input_ids"].shape[1] == (256 if buckets else max(map(_row, samples)))
        with torch.no_grad():
            outs.append(model(b["input_ids"], batch_layout(b), b["pixel_values"]).hidden)
    torch.testing.assert_close(outs[0], outs[1], atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_compiled_flex_forward_compiles_once_per_bucket_and_equals_sdpa():
    """20 batches of 2 rows of varying length (about 40 to 120 tokens, 18 distinct longest rows) through the compiled
    flex forward on CPU (``compile_attention``; forward only: flex has no CPU backward): the graphs compiled are at
    most the buckets met (dynamo's counters), where one per length was compiled before, and every output equals
    SDPA's. fp32 tolerance: 1e-4 relative (the two kernels sum in different orders)."""
    import torch._dynamo
    from torch._dynamo.utils import counters

    from motvla.data.pipeline import to_torch
    from motvla.data.vqa import batch_layout
    from motvla.model import MoTVLA

    torch.manual_seed(0)
    flex = MoTVLA.from_preset("debug", attn_backend="flex", compile_attention=True).eval()
    sdpa = MoTVLA.from_preset("debug", attn_backend="sdpa").eval()
    sdpa.load_state_dict(flex.state_dict())
    samples, pad = _samples(40, seed=1)
    buckets = [64, 128]
    torch._dynamo.reset()
    counters.clear()
    lengths, met = set(), set()
    for i in range(20):
        b = to_torch(collate_vqa(samples[2 * i : 2 * i + 2], pad, buckets))
        lengths.add(max(map(_row, samples[2 * i : 2 * i + 2])))
        met.add(b["input_ids"].shape[1])
        with torch.no_grad():
            got = flex(b["input_ids"], batch_layout(b), b["pixel_values"]).hidden
            want = sdpa(b["input_ids"], batch_layout(b), b["pixel_values"]).hidden
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)
    graphs = counters["stats"]["unique_graphs"]
    assert len(lengths) >= 10, lengths  # without buckets this many distinct shapes would each compile
    # one graph per (bucket, attention shape): the prefix pass and the queries' pass over it
    assert 0 < graphs <= 2 * len(met) <= 2 * len(buckets), (graphs, met)
