"""Stage 0 (generalist pre-training): what it trains, what data it refuses, and the hand-off to stage 1."""

import lightning as L
import pytest
import torch
import yaml

from conftest import make_trainer
from helpers.episodes import scene_episode
from helpers.models import tiny_siglip_dir
from helpers.stages import ROOT
from motvla.cli import main
from motvla.data import Source, VQADataModule, write_shards
from motvla.data.formats import VQA_FORMAT
from motvla.data.procedural import procedural_sample
from motvla.inference.checkpoints import build_stage1_backbone, load_stage1
from motvla.train.checkpointing import AtomicCheckpointIO
from motvla.train.de_sft import DomainExpertSFT
from motvla.train.generalist import GeneralistPretrain


@pytest.fixture(scope="module")
def shapes(tmp_path_factory):
    d = tmp_path_factory.mktemp("shapes0")
    for split, n in (("train", 128), ("val", 32)):
        write_shards(d / split, lambda i, s=split: procedural_sample(i, split=s, image_size=32), n,
                     fmt=VQA_FORMAT, samples_per_shard=32, progress=False)  # fmt: skip
    return d


def _dm(shapes, **kw):
    kw = {"batch_size": 8, "val_batch_size": 16, "num_workers": 0, "samples_per_epoch": 64 * 8,
          "answer_mode": "slow", **kw}  # fmt: skip
    return VQADataModule(
        train=[Source(str(shapes / "train"))], val=[Source(str(shapes / "val"), name="shapes")], **kw
    )


class _Losses(L.Callback):
    def __init__(self) -> None:
        self.losses: list[float] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.losses.append(float(outputs["loss"] if isinstance(outputs, dict) else outputs))


def _fit(shapes, root, steps, **kw):
    torch.manual_seed(0)
    module = GeneralistPretrain(lr=3e-3, warmup_steps=5, **kw)
    losses = _Losses()
    trainer = make_trainer(root, steps, limit_val_batches=2, val_check_interval=steps, plugins=[AtomicCheckpointIO()],
                           callbacks=[_last_checkpoint(root), losses])  # fmt: skip
    trainer.fit(module, datamodule=_dm(shapes))
    module.train_losses = losses.losses
    return module, root / "ckpt" / "last.ckpt"


def _last_checkpoint(root):
    from lightning.pytorch.callbacks import ModelCheckpoint

    return ModelCheckpoint(dirpath=root / "ckpt", save_last=True, save_top_k=0)


# the tests that read `stage0` (60 steps) run on one pytest-xdist worker, which trains it once
STAGE0 = pytest.mark.xdist_group("stage0")


@pytest.fixture(scope="module")
def stage0(shapes, tmp_path_factory):
    """Stage 0 for 60 steps, with the expert's side and the generalist's weights before it."""
    root = tmp_path_factory.mktemp("stage0")
    before = build_stage1_backbone(
        dict(GeneralistPretrain().hparams)
    ).state_dict()  # what configure_model builds
    module, ckpt = _fit(shapes, root, 60)
    return module, ckpt, before, root


@STAGE0
def test_stage0_trains_exactly_the_generalist_side_and_its_loss_goes_down(stage0):
    module, _, before, _ = stage0
    groups = module.model.parameter_groups()
    assert set(module.trainable_names) == {*groups["generalist"], *groups["vision"], *groups["connector"]}
    after = module.model.state_dict()
    for name in (*groups["expert"], *groups["queries"]):  # the expert's side: untouched, bit for bit
        assert torch.equal(after[name], before[name]), name
    assert not torch.equal(
        after["layers.0.gen.mlp.up_proj.weight"], before["layers.0.gen.mlp.up_proj.weight"]
    )
    losses = module.train_losses
    # the first 5 steps against the last 5: next-token loss on the shapes answers falls well below its start (a
    # random 152k-token head starts near ln(152k) = 11.9; measured: see the assertion message on failure)
    assert sum(losses[-5:]) / 5 < 0.7 * sum(losses[:5]) / 5, losses
    recs = module.val_records
    assert recs and all(
        r["total"] > 0 for r in recs
    )  # validation scores the answers' tokens (slow reasoning)


def test_stage0_refuses_motion_steps_fast_answers_and_the_expert(shapes, tmp_path):
    robot = tmp_path / "robot"
    write_shards(robot, lambda i: procedural_sample(i, split="train", image_size=32), 8, fmt=VQA_FORMAT,
                 samples_per_shard=8, progress=False, extra={"episodes": "data/PickCube-v1/episodes/train"})  # fmt: skip
    dm = VQADataModule(
        train=[Source(str(shapes / "train")), Source(str(robot))], answer_mode="slow", num_workers=0
    )
    with pytest.raises(ValueError, match=r"never trains on robot motion steps.*robot"):
        make_trainer(tmp_path, 1).fit(GeneralistPretrain(), datamodule=dm)
    with pytest.raises(ValueError, match="answer_mode: slow"):
        make_trainer(tmp_path, 1).fit(GeneralistPretrain(), datamodule=_dm(shapes, answer_mode="sample"))
    with pytest.raises(ValueError, match=r"generalist side only.*queries"):
        GeneralistPretrain(trainable=["generalist", "queries"])


@STAGE0
def test_stage1_starts_from_the_stage0_generalist_with_the_expert_mirrored(stage0, shapes, tmp_path):
    module0, ckpt, _, _ = stage0
    stage1 = DomainExpertSFT(preset=None, generalist_ckpt=str(ckpt), model_overrides={"num_queries": 16})
    stage1.configure_model()
    m0, m1 = module0.model.state_dict(), stage1.model.state_dict()
    trained0 = set(module0.trainable_names)
    for name in trained0:  # stage 0's generalist, as it trained it
        assert torch.equal(m1[name], m0[name]), name
    for name, v in m1.items():  # the expert starts as a copy of that generalist
        if ".exp." in name and name.replace(".exp.", ".gen.") in m1:
            assert torch.equal(v, m1[name.replace(".exp.", ".gen.")]), name
    assert stage1.trainable_names and not any(".gen." in n for n in stage1.trainable_names)
    assert stage1.base_hash is not None  # the frozen stage-0 generalist is fingerprinted (from its tensors)

    # a stage-1 checkpoint on it loads back with the base checked; the stage-0 checkpoint is not a stage-1 one
    trainer = make_trainer(tmp_path, 2, limit_val_batches=0, plugins=[AtomicCheckpointIO()],
                           callbacks=[_last_checkpoint(tmp_path)])  # fmt: skip
    trainer.fit(stage1, datamodule=_dm(shapes, answer_mode="sample"))
    model, meta = load_stage1(tmp_path / "ckpt" / "last.ckpt")
    assert meta["base_source"] == f"generalist_ckpt={ckpt}"
    assert torch.equal(model.layers[0].gen.mlp.up_proj.weight, m0["layers.0.gen.mlp.up_proj.weight"])
    with pytest.raises(ValueError, match=r"not a de_sft checkpoint.*generalist_pretrain"):
        load_stage1(ckpt)
    # another stage-0 generalist under the same path: the stage-1 checkpoint's base no longer matches
    ck = torch.load(ckpt, weights_only=False)
    k0 = next(k for k in ck["state_dict"] if ".gen." in k)
    ck["state_dict"][k0] = ck["state_dict"][k0] + 1
    other = tmp_path / "stage0-other.ckpt"
    torch.save(ck, other)
    s1 = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=False)
    s1["hyper_parameters"]["generalist_ckpt"] = str(other)
    torch.save(s1, tmp_path / "moved.ckpt")
    with pytest.raises(ValueError, match="another frozen base"):
        load_stage1(tmp_path / "moved.ckpt")
    with pytest.raises(ValueError, match="would change the stage-0 generalist"):
        DomainExpertSFT(
            preset=None, generalist_ckpt=str(ckpt), model_overrides={"hidden_size": 32}
        ).configure_model()


def test_the_shipped_stage0_file_runs_through_the_cli(shapes, tmp_path):
    cfg = yaml.safe_load((ROOT / "stages" / "generalist_pretrain.yaml").read_text())
    t = cfg["trainer"]
    t.update(max_steps=2, val_check_interval=2, limit_val_batches=1, enable_progress_bar=False,
             default_root_dir=str(tmp_path), precision="32-true",
             logger={"class_path": "lightning.pytorch.loggers.CSVLogger", "init_args": {"save_dir": str(tmp_path)}})  # fmt: skip
    t["callbacks"][0]["init_args"].update(dirpath=str(tmp_path / "ckpt"), every_n_train_steps=2)
    t["callbacks"][2]["init_args"] = {"meteor": False}
    d = cfg["data"]["init_args"]
    d.update(train=[{"shards": str(shapes / "train")}], val=[{"shards": str(shapes / "val"), "name": "shapes"}],
             num_workers=0, samples_per_epoch=32, batch_size=8)  # fmt: skip
    path = tmp_path / "generalist_pretrain.yaml"
    path.write_text(yaml.safe_dump(cfg))
    main(["fit", "--config", str(path)])
    ck = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=False)
    assert ck["global_step"] == 2 and ck["motvla"]["stage"] == "generalist_pretrain"
    assert not any(".exp." in k or k == "model.queries" for k in ck["state_dict"])


def test_stage0_continues_pretraining_of_a_local_qwen2(hf_qwen2_dir, shapes, tmp_path):
    """Real weights: a local Qwen2 directory with a SigLIP tower trains its generalist side from the files' weights
    (the connector, which such a pair lacks, from its seeded init)."""
    from safetensors.torch import load_file

    siglip, _ = tiny_siglip_dir(tmp_path / "siglip")
    with pytest.warns(UserWarning, match="connector"):
        module = GeneralistPretrain(preset=None, generalist_dir=str(hf_qwen2_dir), vision_dir=str(siglip), lr=1e-3,
                                    warmup_steps=1)  # fmt: skip
        dm = VQADataModule(train=[Source(str(shapes / "train"))], answer_mode="slow", num_workers=0, batch_size=4,
                           samples_per_epoch=8, tokenizer_dir=str(hf_qwen2_dir))  # fmt: skip
        make_trainer(tmp_path, 2, limit_val_batches=0).fit(module, datamodule=dm)
    groups = module.model.parameter_groups()
    assert set(module.trainable_names) == {*groups["generalist"], *groups["vision"], *groups["connector"]}
    src = load_file(str(hf_qwen2_dir / "model.safetensors"))["model.layers.0.mlp.up_proj.weight"]
    got = module.model.layers[0].gen.mlp.up_proj.weight.detach()
    assert (
        not torch.equal(got, src) and float((got - src).abs().max()) < 0.05
    )  # 2 steps of 1e-3 from the file's


@pytest.fixture(scope="module")
def seen_scenes(tmp_path_factory):
    return write_seen_scenes(tmp_path_factory.mktemp("seen_scenes"))


def write_seen_scenes(root):
    """Scene sets (train / val: other episodes) whose frames show where the red cube is relative to the gripper: a
    red square displaced from the frame's centre by the cube - gripper offset (x down, y across)."""
    import numpy as np

    from motvla.data.robot_vqa import write_scene_vqa
    from motvla.data.scenes import LAYOUTS

    for split, seeds in (("train", range(12)), ("val", range(100, 104))):
        eps = [scene_episode(e, s, T=16) for e in ("PickCube-v1", "StackCube-v1") for s in seeds]
        for ep in eps:
            lay = LAYOUTS[ep.env_id]
            for t, p in enumerate(ep.privileged):
                d = p[lay.objects["red cube"]][:2] - p[lay.tcp_pose][:2]  # metres, within +-0.3
                r, c = (np.clip(16 + d * 40, 3, 28)).astype(int)
                ep.rgb[t] = 120
                ep.rgb[t, r - 3 : r + 3, c - 3 : c + 3] = (220, 30, 30)
        write_shards(root / "episodes" / split, lambda i, eps=eps: eps[i], len(eps), fmt="motvla.episode",
                     samples_per_shard=8, progress=False)  # fmt: skip
        write_scene_vqa(root / "episodes" / split, root / split, 2, per_frame=1, progress=False)
    return root


def _scene_dm(root):
    return VQADataModule(train=[Source(str(root / "train"))], val=[Source(str(root / "val"), name="scenes")],
                         batch_size=16, val_batch_size=64, num_workers=0, samples_per_epoch=16 * 80,
                         answer_mode="slow")  # fmt: skip


def _scene_loss_of(module, dm) -> float:
    module.eval()
    with torch.no_grad():
        b = _tensors(next(iter(dm.val_dataloader())))
        return float(module._scene_loss(b, module._generalist_hidden(b))[0])


def _tensors(batch):
    return {k: torch.as_tensor(v) if hasattr(v, "dtype") else v for k, v in batch.items()}


def test_the_auxiliary_scene_loss_trains_the_vision_side_and_stays_out_of_the_backbone(seen_scenes, tmp_path):
    """model.scene_loss_weight: the head's loss reaches the vision tower, the connector and the language model (not
    the expert's side), it falls on held-out frames, and the head is kept for resuming but is in no backbone stage 1
    loads. Whether the trained tower locates what the questions ask about is measured by
    benchmarks/image_reliance.py (a unit test's few steps fit the quantities' means, not the frames)."""
    torch.manual_seed(0)
    module = GeneralistPretrain(lr=3e-3, warmup_steps=5, scene_loss_weight=1.0)
    module.configure_model()
    dm = _scene_dm(seen_scenes)
    dm.setup("fit")
    b = _tensors(next(iter(dm.train_dataloader())))
    module._scene_loss(b, module._generalist_hidden(b))[0].backward()
    groups = module.model.parameter_groups()
    params = dict(module.model.named_parameters())
    for g in ("vision", "connector", "generalist"):
        assert any(params[n].grad is not None and params[n].grad.abs().sum() > 0 for n in groups[g]), g
    assert all(params[n].grad is None for n in (*groups["expert"], *groups["queries"]))
    module.zero_grad()
    before = _scene_loss_of(module, dm)
    trainer = make_trainer(tmp_path, 15, limit_val_batches=1, val_check_interval=15, plugins=[AtomicCheckpointIO()],
                           callbacks=[_last_checkpoint(tmp_path)])  # fmt: skip
    trainer.fit(module, datamodule=dm)
    assert set(module.trainable_names) == {*groups["generalist"], *groups["vision"], *groups["connector"]}
    # the untrained head predicts near zero where the quantities' means are not (the gripper 1-3 dm up): 15 steps
    # take the held-out loss well below its start (measured 0.57 from 0.78, as 30 steps did)
    after = _scene_loss_of(module, dm)
    assert after < 0.85 * before, (after, before)

    ck = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=False)
    assert any(k.startswith("scene_head.") for k in ck["state_dict"])
    model, _ = load_stage1(tmp_path / "ckpt" / "last.ckpt", stage="generalist_pretrain")
    assert not any("scene_head" in n for n, _ in model.named_parameters())
    stage1 = DomainExpertSFT(preset=None, generalist_ckpt=str(tmp_path / "ckpt" / "last.ckpt"))
    stage1.configure_model()  # stage 1 starts from it
    # resuming keeps the head (it continues); a run without the head refuses the checkpoint, naming the setting
    make_trainer(tmp_path, 17, limit_val_batches=0, plugins=[AtomicCheckpointIO()]).fit(
        GeneralistPretrain(lr=3e-3, warmup_steps=5, scene_loss_weight=1.0), datamodule=_scene_dm(seen_scenes),
        ckpt_path=tmp_path / "ckpt" / "last.ckpt",
    )  # fmt: skip
    with pytest.raises(ValueError, match="scene_loss_weight"):
        make_trainer(tmp_path / "r", 32, plugins=[AtomicCheckpointIO()]).fit(
            GeneralistPretrain(lr=3e-3, warmup_steps=5), datamodule=_scene_dm(seen_scenes),
            ckpt_path=tmp_path / "ckpt" / "last.ckpt",
        )  # fmt: skip
