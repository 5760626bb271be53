"""Stage 1 (domain-expert SFT): configs, frozen sets, loss, checkpoints, the generalist check (fit, resume,
test / predict through the command line and the robot-state token: tests/test_de_sft_runs.py)."""

import io
from contextlib import redirect_stdout
from pathlib import Path

import lightning as L
import pytest
import torch
import torch.nn.functional as F
import yaml

from conftest import make_trainer
from helpers.models import PROBE_IMAGE
from helpers.stages import ROOT, stage1_datamodule
from motvla.cli import main
from motvla.data import write_shards
from motvla.data.formats import VQA_FORMAT, VQASample
from motvla.data.vqa import IGNORE, batch_layout
from motvla.inference.checkpoints import load_stage1
from motvla.inference.placement import Placement
from motvla.train.checkpointing import AtomicCheckpointIO
from motvla.train.de_sft import DomainExpertSFT


def _print_config(*configs):
    buf = io.StringIO()
    args = ["fit"] + [a for c in configs for a in ("--config", str(c))] + ["--print_config"]
    with redirect_stdout(buf), pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code in (0, None)
    return yaml.safe_load(buf.getvalue())


@pytest.mark.parametrize(
    "path", sorted(p.relative_to(ROOT) for p in (ROOT / "stages").glob("*.yaml")), ids=str
)
def test_every_stage_yaml_parses(path, monkeypatch):
    monkeypatch.chdir(ROOT)
    monkeypatch.setenv("MOTVLA_BAGEL_DIR", "/models/BAGEL-7B-MoT")  # the 14B stage's local weights
    cfg = _print_config(path)
    assert cfg["model"]["class_path"].startswith("motvla.train.")


@pytest.mark.parametrize(
    "fragment", sorted(p.relative_to(ROOT) for p in (ROOT / "configs").rglob("*.yaml")), ids=str
)
@pytest.mark.parametrize("stage", ["stages/de_sft.yaml", "stages/ae_dp.yaml"])
def test_every_config_fragment_composes_with_the_stages(stage, fragment, monkeypatch):
    monkeypatch.chdir(ROOT)
    cfg = _print_config(stage, fragment)
    want = yaml.safe_load((ROOT / fragment).read_text())["trainer"]["strategy"]["class_path"]
    assert cfg["trainer"]["strategy"]["class_path"] == want


@pytest.mark.parametrize(
    "stage, fragment, added",
    [
        ("stages/de_sft.yaml", "callbacks/reasoning_metrics.yaml", "ReasoningMetrics"),
        ("stages/ae_dp.yaml", "callbacks/rollout.yaml", "RolloutEvaluation"),
    ],
)
def test_callback_fragments_append(monkeypatch, stage, fragment, added):
    monkeypatch.chdir(ROOT)
    base = [c["class_path"].rsplit(".", 1)[-1] for c in _print_config(stage)["trainer"]["callbacks"]]
    cfg = _print_config(stage, fragment)
    names = [c["class_path"].rsplit(".", 1)[-1] for c in cfg["trainer"]["callbacks"]]
    assert names == [*base, added]


def test_every_callback_fragment_is_tested():
    frags = {f"callbacks/{f.name}" for f in (ROOT / "callbacks").glob("*.yaml")}
    assert frags == {"callbacks/reasoning_metrics.yaml", "callbacks/rollout.yaml"}


def _probe(module):
    m = module.model
    ids, layout, pv = m.encode(
        ["Describe the scene.", "<image> What colour is the circle?"], [[], [PROBE_IMAGE]]
    )
    with torch.no_grad():
        return m.generalist_logits(ids, layout, pv)


def _train_batch(shapes):
    dm = stage1_datamodule(shapes)
    dm.setup()
    return next(iter(dm.train_dataloader()))


def test_chunked_loss_equals_the_plain_head(shapes):
    batch = _train_batch(shapes)
    runs = []
    for chunked in (True, False):
        m = DomainExpertSFT(preset="debug", chunked_loss=chunked)
        m.configure_model()
        loss, st = m._fast_loss(batch)
        loss.backward()
        runs.append(
            (loss.detach(), st["pred"], {n: p.grad for n, p in m.named_parameters() if p.requires_grad})
        )
    (l1, p1, g1), (l2, p2, g2) = runs
    torch.testing.assert_close(l1, l2, atol=1e-5, rtol=1e-5)
    assert torch.equal(p1, p2)
    assert g1.keys() == g2.keys() and len(g1) > 10
    for k in g1:
        torch.testing.assert_close(g1[k], g2[k], atol=1e-6, rtol=1e-4, msg=k)


def test_slow_loss_equals_full_logits_cross_entropy(shapes):
    dm = stage1_datamodule(shapes)
    dm.setup()
    batch = next(b for b in dm.train_dataloader() if (b["labels"] != IGNORE).any())
    m = DomainExpertSFT(preset="debug", variant="generalist", slow_loss_weight=1.0)
    m.configure_model()
    loss = m._slow_loss(batch)
    loss.backward()
    g1 = {n: p.grad.clone() for n, p in m.named_parameters() if p.grad is not None}
    m.zero_grad()
    logits = m.model.generalist_logits(batch["input_ids"], batch_layout(batch), batch["pixel_values"])
    ref = F.cross_entropy(logits[:, :-1].flatten(0, 1), batch["labels"][:, 1:].flatten(), ignore_index=IGNORE)
    ref.backward()
    torch.testing.assert_close(loss, ref, atol=1e-5, rtol=1e-5)
    assert "model.embed_tokens.weight" in g1  # the tied head trains in this variant
    for n, p in m.named_parameters():
        if p.grad is not None:
            torch.testing.assert_close(g1[n], p.grad, atol=1e-6, rtol=1e-4, msg=n)


def test_exact_trainable_set_and_optimizer_state(shapes, tmp_path):
    module = DomainExpertSFT(lr=1e-3, warmup_steps=1)
    module.configure_model()
    want = {
        n
        for n, _ in module.model.named_parameters()
        if ".exp." in n or n in ("expert_norm.weight", "queries")
    }
    assert set(module.trainable_names) == want
    assert {n for n, p in module.model.named_parameters() if p.requires_grad} == want
    trainer = make_trainer(tmp_path, 2, enable_checkpointing=False)
    trainer.fit(module, datamodule=stage1_datamodule(shapes))
    opt = trainer.optimizers[0]
    in_opt = {id(p) for g in opt.param_groups for p in g["params"]}
    named = dict(module.model.named_parameters())
    assert in_opt == {id(named[n]) for n in want}
    assert all(id(p) in in_opt for p in opt.state)  # no optimizer state for a frozen parameter
    assert not module.model.vision.training and not module.model.layers[0].gen.training


def test_loss_falls_and_frozen_generalist_is_bit_identical(shapes, tmp_path):
    torch.manual_seed(0)
    module = DomainExpertSFT(lr=2e-3, warmup_steps=5)
    module.configure_model()
    before = _probe(module)
    trainer = make_trainer(tmp_path, 60, enable_checkpointing=False, log_every_n_steps=1)
    losses = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            losses.append(float(outputs["loss"]))

    trainer.callbacks.append(Record())
    trainer.fit(module, datamodule=stage1_datamodule(shapes, samples_per_epoch=480))
    assert len(losses) == 60
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.8 * first, (first, last)  # an untrained model stays at ~10.2 (ln V is 11.9)
    assert torch.equal(_probe(module), before)


@pytest.mark.parametrize(("trainable", "unchanged"), [(None, 1.0), (["expert", "queries", "connector"], 0.0)])
def test_generalist_check_sees_the_shared_vision_path(shapes, tmp_path, trainable, unchanged):
    from motvla.train.callbacks.reasoning_metrics import ReasoningMetrics

    cb = ReasoningMetrics(meteor=False, table_rows=0, check_tokens=4)
    module = DomainExpertSFT(lr=1e-2, warmup_steps=1, trainable=trainable)
    trainer = make_trainer(
        tmp_path, 3, enable_checkpointing=False, callbacks=[cb], limit_val_batches=1, val_check_interval=3
    )
    trainer.fit(module, datamodule=stage1_datamodule(shapes))
    assert any("<image>" in p for p in cb._probe_prompts)
    # the connector is shared with the generalist: training it changes what the generalist sees
    assert trainer.callback_metrics["val/generalist_unchanged"].item() == unchanged


def test_generalist_variant_changes_the_generalist(shapes, tmp_path):
    module = DomainExpertSFT(variant="generalist", lr=1e-3, warmup_steps=1)
    module.configure_model()
    assert any(".gen." in n for n in module.trainable_names)
    before = _probe(module)
    make_trainer(tmp_path, 3, enable_checkpointing=False).fit(module, datamodule=stage1_datamodule(shapes))
    assert not torch.equal(_probe(module), before)


def test_lora_trains_adapters_only(shapes, tmp_path):
    module = DomainExpertSFT(lora_rank=4, lr=1e-3, warmup_steps=1)
    module.configure_model()
    names = set(module.trainable_names)
    assert names and all("lora_" in n or n in ("queries", "expert_norm.weight") for n in names)
    assert any(".exp.self_attn.q_proj.lora_A" in n for n in names)
    assert not any(".gen." in n for n in names)
    before = {n: p.detach().clone() for n, p in module.model.named_parameters()}
    make_trainer(tmp_path, 2, enable_checkpointing=False).fit(module, datamodule=stage1_datamodule(shapes))
    changed = {n for n, p in module.model.named_parameters() if not torch.equal(p, before[n])}
    assert changed <= names  # the base expert, the generalist and vision are untouched
    assert any(".lora_B." in n for n in changed)  # lora_B starts at zero: the adapters learned something


def test_stage1_on_a_bagel_base_tokenises_as_bagel(shapes, tmp_path, tokenizer):
    """``bagel_dir``: the batches carry BAGEL's format and positions (the same tokens ``model.encode`` makes),
    stage 1 trains the expert on it, and its checkpoint is reasoned with that format."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent / "helpers"))
    import bagel_reference as ref

    d = tmp_path / "bagel"
    c = ref.TinyBagel()
    ref.write_checkpoint(d, c, tokenizer)
    kw = {"image_size": 32, "num_image_tokens": 64}  # the fixture's full 8x8 grid of 4 px patches
    with pytest.raises(ValueError, match=r"prompt_format is 'bagel' but data\.prompt_format='chatml'"):
        make_trainer(tmp_path, 1, enable_checkpointing=False).fit(
            DomainExpertSFT(preset=None, bagel_dir=str(d)),
            datamodule=stage1_datamodule(shapes, prompt_format="chatml", **kw),
        )
    dm = stage1_datamodule(shapes)  # resolution, image tokens and prompt format: taken from the BAGEL model
    module = DomainExpertSFT(preset=None, bagel_dir=str(d), lr=1e-3, warmup_steps=1)
    trainer = make_trainer(tmp_path / "run", 3, enable_checkpointing=False)
    trainer.fit(module, datamodule=dm)
    model = module.model
    batch = next(iter(dm.train_dataloader()))
    for b in range(2):
        ids, layout, _ = model.encode(batch["prompt"][b], images=torch.zeros(1, 3, 32, 32).unbind(0))
        n = int(batch["valid"][b].sum()) - (
            0 if batch["is_fast"][b] else int((batch["labels"][b] != IGNORE).sum())
        )
        row = slice(batch["input_ids"].shape[1] - int(batch["valid"][b].sum()), None)
        assert batch["input_ids"][b, row][:n].tolist() == ids[0].tolist()
        assert batch["position_ids"][b, row][:n].tolist() == layout.position_ids[0].tolist()
    assert ids[0, 0] == model.prompts.vision_start  # BAGEL's chat order: the image split first
    ckpt_path = tmp_path / "bagel_stage1.ckpt"
    trainer.save_checkpoint(ckpt_path)
    loaded, meta = load_stage1(ckpt_path)
    assert loaded.config.prompt_format == "bagel" and meta["config"]["prompt_format"] == "bagel"
    ckpt = AtomicCheckpointIO().load_checkpoint(ckpt_path)
    ckpt["motvla"]["config"]["prompt_format"] = "chatml"
    bad = tmp_path / "other_format.ckpt"
    torch.save(ckpt, bad)
    with pytest.raises(ValueError, match="trained with prompt format 'chatml' but this run builds 'bagel'"):
        load_stage1(bad)


def test_data_tokenised_with_another_chat_template_is_refused(shapes, hf_qwen2_dir, tmp_path):
    import shutil

    tok = tmp_path / "tok"
    tok.mkdir()
    for f in ("tokenizer.json", "tokenizer_config.json"):
        shutil.copy(hf_qwen2_dir / f, tok / f)
    (tok / "chat_template.jinja").write_text(
        "{% for m in messages %}<|im_start|>{{ m['role'] }}: {{ m['content'] }}<|im_end|>{% endfor %}"
        "{% if add_generation_prompt %}<|im_start|>assistant: {% endif %}"
    )
    dm = stage1_datamodule(shapes, prompt_format="chat_template", tokenizer_dir=str(tok))
    module = DomainExpertSFT(preset=None, generalist_dir=str(hf_qwen2_dir))
    with pytest.raises(ValueError, match=r"data\.tokenizer_dir=.*tokenises prompts differently"):
        make_trainer(tmp_path, 1, enable_checkpointing=False).fit(module, datamodule=dm)


def test_architecture_is_typed_in_the_yaml(tmp_path, monkeypatch, capsys):
    """model_overrides is a typed dataclass: --print_config shows every field and a misspelt one is named."""
    monkeypatch.chdir(ROOT)
    cfg = _print_config("stages/de_sft.yaml")
    mo = cfg["model"]["init_args"]["model_overrides"]
    assert mo["state_dim"] == 25 and "num_queries" in mo and "prompt_format" in mo and "vision" in mo
    bad = yaml.safe_load((ROOT / "stages" / "de_sft.yaml").read_text())
    bad["model"]["init_args"]["model_overrides"] = {"state_dimm": 25}
    bad["model"]["init_args"]["preset"] = "huge"
    (tmp_path / "bad.yaml").write_text(yaml.safe_dump(bad))
    with pytest.raises(SystemExit):
        main(["fit", "--config", str(tmp_path / "bad.yaml"), "--print_config"])
    err = capsys.readouterr().err
    assert "state_dimm" in err or "huge" in err


def test_preset_literal_names_every_preset():
    """One Literal (motvla.core.names) names the presets the model builds, for the stages and every command."""
    import typing

    from motvla.cli import commands, deploy
    from motvla.core.names import Preset
    from motvla.model import config

    assert set(typing.get_args(Preset)) == set(config.PRESETS)
    assert config.Preset is commands.Preset is deploy.Preset is Preset


def test_data_takes_the_models_settings(shapes, tmp_path):
    """Resolution, image tokens, queries, state width and prompt format come from the model unless set; set to
    another value, the data module names both."""
    module = DomainExpertSFT(model_overrides={"state_dim": 0, "num_queries": 24})
    dm = stage1_datamodule(shapes)
    make_trainer(tmp_path, 1, enable_checkpointing=False).fit(module, datamodule=dm)
    assert dm.model_settings["num_queries"] == 24 and dm.encoder.num_queries == 24
    batch = next(iter(dm.train_dataloader()))
    assert batch["query_targets"].shape[1] == 24
    module = DomainExpertSFT(model_overrides={"state_dim": 0})
    with pytest.raises(ValueError, match=r"model's num_queries is 16 but data\.num_queries=24"):
        make_trainer(tmp_path, 1, enable_checkpointing=False).fit(
            module, datamodule=stage1_datamodule(shapes, num_queries=24)
        )


def test_a_non_finite_loss_stops_stage_1(shapes, tmp_path):
    module = DomainExpertSFT(model_overrides={"state_dim": 0}, lr=1e-3, warmup_steps=1)
    real = module._fast_loss

    def poisoned(batch, full_logits=False):
        loss, st = real(batch, full_logits)
        return (loss * float("nan") if module.global_step == 1 else loss), st

    module._fast_loss = poisoned
    with pytest.raises(
        FloatingPointError, match=r"training loss is nan at step 1 \(batch samples \['procedural"
    ):
        make_trainer(tmp_path, 4, enable_checkpointing=False).fit(
            module, datamodule=stage1_datamodule(shapes)
        )


def test_activation_checkpointing_gives_the_same_loss_and_gradients(shapes):
    """Recomputing the expert's layers in backward changes memory, not the result: the same loss and gradients
    as keeping the activations, and backward runs the expert's layers a second time (counted)."""
    batch = _train_batch(shapes)
    runs = []
    for ckpt in (False, True):
        m = DomainExpertSFT(preset="debug", activation_checkpointing=ckpt)
        m.configure_model()
        half, calls = m.model.layers[0].exp, [0]
        qkv = half.qkv

        def counted(*a, qkv=qkv, calls=calls, **k):
            calls[0] += 1
            return qkv(*a, **k)

        half.qkv = counted
        loss, _ = m._fast_loss(batch)
        loss.backward()
        grads = {n: p.grad for n, p in m.named_parameters() if p.requires_grad}
        runs.append((loss.detach(), grads, calls[0]))
    (l1, g1, c1), (l2, g2, c2) = runs
    torch.testing.assert_close(l2, l1)
    assert g1.keys() == g2.keys() and len(g1) > 10
    for k in g1:
        torch.testing.assert_close(g2[k], g1[k], msg=k)
    assert c1 == 1 and c2 == 2


def test_a_base_read_from_files_is_fingerprinted_from_its_files(shapes, hf_qwen2_dir, tmp_path, monkeypatch):
    """A generalist from a model directory is identified by its files (names, sizes, sha256; cached per file),
    not by hashing its tensors; a changed weight file is another base, refused on load; a checkpoint that
    recorded the older tensor hash still loads."""
    import shutil

    from motvla.inference.checkpoints import fingerprint, safe_load

    monkeypatch.setenv("MOTVLA_CACHE_DIR", str(tmp_path / "cache"))
    base = tmp_path / "qwen"
    shutil.copytree(hf_qwen2_dir, base)
    text = tmp_path / "text"  # the tiny Qwen2 has no vision tower: text-only samples
    for split in ("train", "val"):
        write_shards(text / split, lambda i, s=split: VQASample(key=f"t-{s}-{i}", prompt="Name a colour.",
                     answer=["red", "blue"][i % 2], source="text", mode="fast"), 16, fmt=VQA_FORMAT,
                     progress=False)  # fmt: skip
    module = DomainExpertSFT(preset=None, generalist_dir=str(base), lr=1e-3, warmup_steps=1)
    trainer = make_trainer(tmp_path / "run", 1, limit_val_batches=0, plugins=[AtomicCheckpointIO()])
    trainer.fit(module, datamodule=stage1_datamodule(text, batch_size=4))
    assert module.base_hash.startswith("files:")
    # the same hash from tensors that hold nothing (meta: as ZeRO-3's placeholders): no tensor byte is read
    from motvla.inference.checkpoints import base_fingerprint

    frozen = [(n, p.to("meta")) for n, p in module.model.named_parameters() if not p.requires_grad]
    assert base_fingerprint(dict(module.hparams), frozen) == module.base_hash
    assert (tmp_path / "cache" / "file-sha256.json").is_file()  # the next start reads no weight file
    ckpt = tmp_path / "last.ckpt"
    trainer.save_checkpoint(ckpt)
    model, meta = load_stage1(ckpt)
    assert meta["base_hash"] == module.base_hash
    # built for a device in bf16 (on the meta device, then each stored tensor cast into place): the CPU build's
    # weights cast, the head still tied, and the same hashes (taken on the stored fp32 tensors, read again)
    bf16 = Placement(torch.device("cpu"), torch.bfloat16)
    placed, placed_meta = load_stage1(ckpt, place=bf16)
    assert placed_meta["trained_hash"] == meta["trained_hash"]
    want, got = model.state_dict(), placed.state_dict()
    assert got.keys() == want.keys()
    for k, v in want.items():
        assert got[k].dtype == (torch.bfloat16 if v.is_floating_point() else v.dtype), k
        assert torch.equal(got[k], v.to(got[k].dtype)), k
    assert placed.lm_head.weight is placed.embed_tokens.weight
    # a checkpoint from before file fingerprints: its tensor hash is compared with the tensors
    old = safe_load(ckpt)  # a module trained from Python records its data Sources
    trained = set(old["motvla"]["trainable"])
    old["motvla"]["base_hash"] = fingerprint(
        [(n, p) for n, p in model.named_parameters() if n not in trained]
    )
    torch.save(old, tmp_path / "old.ckpt")
    load_stage1(tmp_path / "old.ckpt")
    load_stage1(tmp_path / "old.ckpt", place=bf16)  # the frozen bytes read again for the hash
    # one weight changed in the file (same size): another base
    w = next(base.glob("*.safetensors"))
    data = bytearray(w.read_bytes())
    data[-5] ^= 0xFF
    w.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="another frozen base"):
        load_stage1(ckpt)
