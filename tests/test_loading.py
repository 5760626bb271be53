"""Loading from HF Qwen2, SigLIP and BAGEL layouts, save/load round trip, and clear errors."""

import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from helpers.models import tiny_siglip_dir
from motvla import CheckpointError, MoTVLA


def _same_fast(a, b, prompt="Your meta task is: pick up the cube.", images=None):
    ra, rb = a.fast_reason(prompt, images), b.fast_reason(prompt, images)
    return torch.allclose(ra.hidden, rb.hidden, atol=1e-6)


def test_from_generalist_loads_every_generalist_weight(hf_qwen2_dir):
    model = MoTVLA.from_generalist(hf_qwen2_dir)
    hf = load_file(str(hf_qwen2_dir / "model.safetensors"))
    assert torch.equal(model.layers[1].gen.self_attn.k_proj.bias, hf["model.layers.1.self_attn.k_proj.bias"])
    assert torch.equal(model.norm.weight, hf["model.norm.weight"])
    # mirrored, not shared
    assert torch.equal(model.layers[1].exp.mlp.down_proj.weight, hf["model.layers.1.mlp.down_proj.weight"])
    assert model.config.num_key_value_heads == 2 and not model.config.generalist_qk_norm


def test_sharded_checkpoint_loads_the_same(hf_qwen2_dir, tmp_path):
    from transformers import Qwen2ForCausalLM

    ref = Qwen2ForCausalLM.from_pretrained(hf_qwen2_dir)
    ref.save_pretrained(tmp_path, max_shard_size="2MB")
    assert (tmp_path / "model.safetensors.index.json").is_file()
    for f in ("tokenizer.json", "tokenizer_config.json", "chat_template.jinja", "vocab.json", "merges.txt"):
        if (hf_qwen2_dir / f).exists():
            shutil.copy(hf_qwen2_dir / f, tmp_path / f)
    torch.manual_seed(0)
    a = MoTVLA.from_generalist(hf_qwen2_dir)
    torch.manual_seed(0)
    b = MoTVLA.from_generalist(tmp_path)
    assert _same_fast(a, b)


def test_not_a_qwen2_directory(tmp_path, hf_qwen2_dir):
    with pytest.raises(CheckpointError, match=r"config\.json"):
        MoTVLA.from_generalist(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "llama"}))
    with pytest.raises(CheckpointError, match=r"not a Qwen2/Qwen2\.5 checkpoint.*llama"):
        MoTVLA.from_generalist(tmp_path)
    with pytest.raises(CheckpointError, match="not a directory"):
        MoTVLA.from_generalist(tmp_path / "nope")


def _copy_dir_with(hf_qwen2_dir, tmp_path, edit):
    for f in hf_qwen2_dir.iterdir():
        shutil.copy(f, tmp_path / f.name)
    sd = load_file(str(tmp_path / "model.safetensors"))
    edit(sd)
    save_file(sd, str(tmp_path / "model.safetensors"))
    return tmp_path


def test_missing_key_is_named(hf_qwen2_dir, tmp_path):
    d = _copy_dir_with(hf_qwen2_dir, tmp_path, lambda sd: sd.pop("model.layers.1.mlp.up_proj.weight"))
    with pytest.raises(CheckpointError, match=r"lacks 1 key.*layers\.1\.gen\.mlp\.up_proj\.weight"):
        MoTVLA.from_generalist(d)


def test_unexpected_key_is_named(hf_qwen2_dir, tmp_path):
    d = _copy_dir_with(
        hf_qwen2_dir, tmp_path, lambda sd: sd.__setitem__("model.layers.0.adapter.weight", torch.zeros(2))
    )
    with pytest.raises(CheckpointError, match=r"unexpected key.*model\.layers\.0\.adapter\.weight"):
        MoTVLA.from_generalist(d)


def test_wrong_shape_is_named(hf_qwen2_dir, tmp_path):
    d = _copy_dir_with(hf_qwen2_dir, tmp_path, lambda sd: sd.__setitem__("model.norm.weight", torch.ones(65)))
    with pytest.raises(CheckpointError, match=r"shape mismatch.*norm\.weight"):
        MoTVLA.from_generalist(d)


def test_no_weights_and_no_tokenizer(hf_qwen2_dir, tmp_path):
    shutil.copy(hf_qwen2_dir / "config.json", tmp_path / "config.json")
    with pytest.raises(CheckpointError, match="tokenizer"):
        MoTVLA.from_generalist(tmp_path)
    with pytest.raises(CheckpointError, match=r"no model\.safetensors"):
        MoTVLA.from_generalist(tmp_path, tokenizer_dir=hf_qwen2_dir)


def test_save_pretrained_round_trip(tmp_path):
    model = MoTVLA.from_preset("debug")
    with torch.no_grad():
        model.queries.add_(1.0)
        model.layers[0].exp.mlp.up_proj.weight.mul_(2.0)
    model.save_pretrained(tmp_path)
    loaded = MoTVLA.from_pretrained(tmp_path)
    for (n, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), n
    s = model.config.vision.image_size
    img = torch.rand(3, s, s)
    assert _same_fast(model, loaded, images=img)
    assert (
        loaded.slow_reason("hi", max_new_tokens=4).token_ids
        == model.slow_reason("hi", max_new_tokens=4).token_ids
    )


def test_from_pretrained_rejects_other_layouts(tmp_path, hf_qwen2_dir):
    with pytest.raises(CheckpointError, match=r"use MoTVLA\.from_generalist"):
        MoTVLA.from_pretrained(hf_qwen2_dir)
    model = MoTVLA.from_preset("debug")
    model.save_pretrained(tmp_path)
    sd = load_file(str(tmp_path / "model.safetensors"))
    sd.pop("queries")
    save_file(sd, str(tmp_path / "model.safetensors"))
    with pytest.raises(CheckpointError, match="queries"):
        MoTVLA.from_pretrained(tmp_path)


@pytest.mark.parametrize("full", [False, True], ids=["vision-model", "full-siglip"])
def test_siglip_directory(hf_qwen2_dir, tmp_path, full):
    d, vis = tiny_siglip_dir(tmp_path, full)
    with pytest.warns(UserWarning, match="connector is randomly initialised"):
        model = MoTVLA.from_generalist(hf_qwen2_dir, vision_dir=d)
    px = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        want = vis(pixel_values=px).last_hidden_state
        got = model.vision.encoder(pixel_values=px).last_hidden_state
    assert torch.allclose(got, want, atol=1e-6)


def test_hf_base_uses_its_tokenizers_chat_template(hf_qwen2_dir, tmp_path):
    """An HF Qwen2.5 directory is prompted with its own chat template; a tokenizer without one gets ChatML."""
    model = MoTVLA.from_generalist(hf_qwen2_dir)
    assert model.config.prompt_format == "chat_template"
    conv = [
        {"role": "user", "content": "What colour is the cube?"},
        {"role": "assistant", "content": "Red."},
        {"role": "user", "content": "And the other one?"},
    ]
    ids, layout, _ = model.encode(conv)
    want = model.tokenizer.apply_chat_template(conv, add_generation_prompt=True, tokenize=False)
    assert ids[0].tolist() == model.tokenizer(want, add_special_tokens=False).input_ids
    assert layout.position_ids[0].tolist() == list(range(ids.shape[1]))
    with pytest.warns(UserWarning, match="connector"):
        vis = MoTVLA.from_generalist(hf_qwen2_dir, vision_dir=tiny_siglip_dir(tmp_path / "siglip")[0])
    ids, layout, _ = vis.encode("<image> What is it?", images=torch.rand(3, 32, 32))
    rendered = vis.tokenizer.apply_chat_template(
        [{"role": "user", "content": "<image> What is it?"}], add_generation_prompt=True, tokenize=False
    )
    before, after = (vis.tokenizer(t, add_special_tokens=False).input_ids for t in rendered.split("<image>"))
    p = vis.prompts
    assert ids[0].tolist() == [*before, p.vision_start, *[p.image_pad] * 16, p.vision_end, *after]
    for f in hf_qwen2_dir.iterdir():
        if f.name != "chat_template.jinja":
            shutil.copy(f, tmp_path / f.name)
    cfg = json.loads((tmp_path / "tokenizer_config.json").read_text())
    cfg.pop("chat_template", None)
    (tmp_path / "tokenizer_config.json").write_text(json.dumps(cfg))
    plain = MoTVLA.from_generalist(tmp_path)
    assert plain.config.prompt_format == "chatml"
    assert plain.encode("Hi")[0][0, :3].tolist() == plain.tokenizer("<|im_start|>system\n").input_ids


def test_lora_adapters_round_trip_in_peft_format_and_merge(tmp_path):
    """A LoRA model saves its base plus peft's adapter files; both loaders read them (ours and peft's own), and
    merging gives the same function without peft."""
    from peft import PeftModel

    from motvla.model.lora import ADAPTER_CONFIG, ADAPTER_WEIGHTS, add_lora

    model = MoTVLA.from_preset("debug")
    add_lora(model, rank=4, alpha=16)
    with torch.no_grad():
        for n, p in model.named_parameters():
            if ".lora_" in n:
                p.normal_(0, 0.1)  # trained adapters (lora_B starts at zero)
    img = torch.rand(3, 32, 32)
    want = model.fast_reason("Your meta task is: pick up the cube.", images=img).hidden
    model.save_pretrained(tmp_path / "lora")
    assert (tmp_path / "lora" / ADAPTER_CONFIG).is_file() and (tmp_path / "lora" / ADAPTER_WEIGHTS).is_file()
    base_keys = set(load_file(str(tmp_path / "lora" / "model.safetensors")))
    assert not any("lora_" in k or "base_layer" in k for k in base_keys)
    loaded = MoTVLA.from_pretrained(tmp_path / "lora")
    got = loaded.fast_reason("Your meta task is: pick up the cube.", images=img).hidden
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    merged = MoTVLA.from_pretrained(tmp_path / "lora", merge_lora=True)
    assert not any("lora_" in n for n, _ in merged.named_parameters())
    got = merged.fast_reason("Your meta task is: pick up the cube.", images=img).hidden
    torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    model.save_pretrained(tmp_path / "merged", merge_lora=True)
    assert not (tmp_path / "merged" / ADAPTER_CONFIG).exists()
    assert any("lora_" in n for n, _ in model.named_parameters())  # the saved copy was merged, not the model
    got = MoTVLA.from_pretrained(tmp_path / "merged").fast_reason(
        "Your meta task is: pick up the cube.", images=img
    )
    torch.testing.assert_close(got.hidden, want, atol=1e-5, rtol=0)
    # peft's own loader reads the adapter files onto the base model
    plain = MoTVLA.from_preset("debug")
    missing, unexpected = plain.load_state_dict(
        load_file(str(tmp_path / "lora" / "model.safetensors")), strict=False
    )
    assert missing == ["lm_head.weight"] and not unexpected  # the head is tied to the embeddings
    peft_model = PeftModel.from_pretrained(plain, str(tmp_path / "lora"))
    got = peft_model.base_model.model.fast_reason("Your meta task is: pick up the cube.", images=img).hidden
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)


def test_what_the_files_lack_is_drawn_per_name_from_the_seed(hf_qwen2_dir, tmp_path):
    """Queries, the state token and a Qwen2 + SigLIP pair's connector are not in the files: each is drawn from its
    own generator (seed and name), so a build into shards, which makes them in another order, gets the same values.
    Same seed, same values; another seed, others; biases zero, norms one, weights at the init's 0.02."""
    siglip, _ = tiny_siglip_dir(tmp_path / "siglip")

    def build(seed):
        torch.manual_seed(seed)
        with pytest.warns(UserWarning, match="connector"):
            return MoTVLA.from_generalist(hf_qwen2_dir, vision_dir=siglip, state_dim=4, expert_qk_norm=True)

    a, b, c = build(0), build(0), build(1)
    drawn = ["queries", "state_encoder.null", "vision.connector.fc1.weight", "state_encoder.mlp.fc2.weight"]
    for name in drawn:
        pa, pb, pc = (m.get_parameter(name) for m in (a, b, c))
        assert torch.equal(pa, pb) and not torch.equal(pa, pc), name
        # 0.02 is the init's std; over >= 64 draws the sample std is within 35% of it
        assert 0.013 < float(pa.detach().std()) < 0.027, (name, float(pa.detach().std()))
    assert not a.vision.connector.fc1.bias.any()
    assert torch.equal(a.layers[0].exp.q_norm.weight, torch.ones_like(a.layers[0].exp.q_norm.weight))
    # what the files hold is not drawn: the generalist's weights equal the file's, the expert mirrors them
    src = load_file(str(hf_qwen2_dir / "model.safetensors"))
    assert torch.equal(a.layers[1].gen.mlp.up_proj.weight, src["model.layers.1.mlp.up_proj.weight"])
    assert torch.equal(a.layers[1].exp.mlp.up_proj.weight, src["model.layers.1.mlp.up_proj.weight"])
    with pytest.raises(ValueError, match="SigLIP"):
        a.init_tensor("vision.encoder.post_layernorm.weight", 0)


def test_lazy_weights_read_headers_then_only_the_rows_asked_for(tmp_path):
    from motvla.model.weights import lazy_safetensors_dir

    t = torch.arange(40, dtype=torch.float32).reshape(10, 4)
    save_file({"w": t, "b": torch.ones(3, dtype=torch.bfloat16)}, str(tmp_path / "model.safetensors"))
    lazy = lazy_safetensors_dir(tmp_path)
    assert lazy["w"].shape == (10, 4) and lazy["b"].dtype == torch.bfloat16
    assert torch.equal(lazy["w"].load((3, 7)), t[3:7]) and torch.equal(lazy["w"].load(), t)
    flipped = lazy["w"].then(lambda x: x.t())
    assert flipped.shape == (4, 10) and torch.equal(flipped.load(), t.t())
    with pytest.raises(ValueError, match="transformed"):
        flipped.load((0, 2))
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "model.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!")
    with pytest.raises(CheckpointError, match="header"):
        lazy_safetensors_dir(tmp_path / "bad")
