"""`motvla export`: stage checkpoints (files here; sharded directories in test_distributed.py) consolidated into
directories that load without Lightning, with the outputs of the live model."""

import json

import pytest
import torch

from conftest import make_trainer
from helpers.models import fast_hidden
from helpers.stages import stage1_datamodule, stage2_yaml
from motvla import MoTVLA
from motvla.cli import main
from motvla.train.checkpointing import AtomicCheckpointIO
from motvla.train.de_sft import DomainExpertSFT


def test_export_of_stage1_reloads_strictly_with_the_live_models_outputs(shapes, tmp_path):
    module = DomainExpertSFT(lr=3e-3, warmup_steps=1, model_overrides={"state_dim": 0})
    trainer = make_trainer(tmp_path, 3, limit_val_batches=0, plugins=[AtomicCheckpointIO()])
    trainer.fit(module, datamodule=stage1_datamodule(shapes))
    ckpt = tmp_path / "last.ckpt"
    trainer.save_checkpoint(ckpt)
    live = fast_hidden(module.model)
    main(["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "export")])
    info = json.loads((tmp_path / "export" / "motvla_export.json").read_text())
    assert info["stage"] == "de_sft" and info["global_step"] == 3
    reloaded = MoTVLA.from_pretrained(tmp_path / "export")  # strict: every key of the model must be there
    torch.testing.assert_close(fast_hidden(reloaded), live)
    # the trained tensors moved (an export of the frozen base alone would not give the live outputs)
    fresh = DomainExpertSFT(model_overrides={"state_dim": 0})
    fresh.configure_model()
    assert not torch.allclose(fast_hidden(fresh.model), live)


def test_export_of_stage2_is_a_policy_directory(data, stage1, tmp_path):

    from motvla.inference.policy import Policy

    main(["fit", "--config", str(stage2_yaml(tmp_path, data, stage1, 2))])
    last = tmp_path / "ckpt" / "last.ckpt"
    main(["export", "--checkpoint", str(last), "--out", str(tmp_path / "policy")])
    a, b = Policy.from_checkpoint(last), Policy.from_checkpoint(tmp_path / "policy")
    for (k, v), (k2, v2) in zip(a.expert.state_dict().items(), b.expert.state_dict().items(), strict=True):
        assert k == k2 and torch.equal(v, v2), k
    size = a.backbone.config.vision.image_size
    frame = torch.randint(0, 255, (size, size, 3), dtype=torch.uint8).numpy()
    state = torch.zeros(a.backbone.config.state_dim).numpy()  # the robot state (the expert also reads extra)
    ha = a.backbone.fast_reason(a.spec.task_prompts[0], [frame], state=state).hidden
    hb = b.backbone.fast_reason(b.spec.task_prompts[0], [frame], state=state).hidden
    torch.testing.assert_close(hb, ha)


def test_export_refuses_a_checkpoint_that_is_not_a_stage_checkpoint(tmp_path):
    torch.save({"state_dict": {}}, tmp_path / "x.ckpt")
    with pytest.raises(SystemExit) as e:
        main(["export", "--checkpoint", str(tmp_path / "x.ckpt"), "--out", str(tmp_path / "out")])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        main(["export", "--checkpoint", str(tmp_path / "missing.ckpt"), "--out", str(tmp_path / "out")])
