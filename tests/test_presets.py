"""Presets, parameter counts on the meta device, and the exact trainable set of the stage-1 freeze."""

import pytest
import torch

from motvla import MoTVLA, preset
from motvla.model.config import PRESETS
from motvla.train.freezing import set_trainable


def _meta(name, **kw):
    with torch.device("meta"):
        return MoTVLA(preset(name, **kw))


def _backbone_params(model):
    g = model.parameter_groups()
    named = dict(model.named_parameters())
    return sum(named[n].numel() for n in g["generalist"] + g["expert"])


def test_7b_preset_is_14b_on_meta_without_memory():
    model = _meta("7b")
    assert all(p.is_meta for p in model.parameters())
    n = _backbone_params(model)
    # Qwen2.5-7B (7,615,616,512) + a mirrored copy of its decoder layers and final norm.
    assert 14.0e9 < n < 14.3e9, n
    assert model.config.num_key_value_heads == 4 and model.config.vision.num_image_tokens == 729


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_builds_on_meta(name):
    model = _meta(name)
    assert len(model.layers) == model.config.num_hidden_layers


def test_05b_preset_matches_qwen25_05b():
    model = _meta("0.5b")
    g = model.parameter_groups()
    named = dict(model.named_parameters())
    gen = sum(named[n].numel() for n in g["generalist"])
    # Qwen2.5-0.5B has 494,032,768 parameters (tied embeddings) and no QK-norm; this preset adds BAGEL's.
    qk = 24 * 2 * 64
    assert gen == 494_032_768 + qk


def test_unknown_preset_and_override():
    with pytest.raises(ValueError, match="unknown preset 'huge'"):
        preset("huge")
    with pytest.raises(ValueError, match=r"unknown MoTVLAConfig overrides \['num_querys'\]"):
        preset("debug", num_querys=8)
    assert preset("debug", num_queries=24).num_queries == 24


def test_stage1_freeze_trains_exactly_expert_and_queries():
    model = MoTVLA.from_preset("debug")
    names = set_trainable(model, ["expert", "queries"])
    want = {n for n, _ in model.named_parameters() if ".exp." in n or n in ("expert_norm.weight", "queries")}
    assert set(names) == want
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable == want
    assert not any(p.requires_grad for n, p in model.named_parameters() if n.startswith("vision."))
    assert not model.embed_tokens.weight.requires_grad and not model.lm_head.weight.requires_grad
    assert not model.vision.training  # frozen parts in eval mode
    assert not model.layers[0].gen.training and model.layers[0].exp.training
    # after a backward, only the trainable set has gradients
    ids, lay, pv = model.encode("Your meta task is: stack the cube.", torch.rand(3, 32, 32))
    model(ids, lay, pv).logits.sum().backward()
    with_grad = {n for n, p in model.named_parameters() if p.grad is not None}
    assert with_grad == want


def test_extra_trainable_patterns_and_typos():
    model = MoTVLA.from_preset("debug")
    names = set_trainable(model, ["expert", "queries", "connector"])
    assert any(n.startswith("vision.connector.") for n in names)
    with pytest.raises(ValueError, match=r"'layers\.\*\.expret\.\*' matches no parameter"):
        set_trainable(model, ["layers.*.expret.*"])
