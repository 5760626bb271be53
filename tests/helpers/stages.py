"""The stage-1 (domain-expert SFT) and stage-2 (action-expert diffusion policy) runs many test modules start.

- :func:`stage1_datamodule`, :func:`stage1_yaml`, :func:`fit_cli`: stage 1 on tiny VQA shards (the ``shapes``
  fixture, optionally the robot set of tests/test_de_sft_runs.py);
- :func:`stage2_datamodule`, :func:`stage2_trainer`, :func:`stage2_yaml`: stage 2 on tiny episode shards (the
  ``data`` fixture) over a stage-1 checkpoint (the ``stage1`` fixture), with the tiny expert :data:`TINY_EXPERT`.
"""

from pathlib import Path

import yaml

from conftest import make_trainer
from motvla.cli import main
from motvla.data import EpisodeDataModule, Source, VQADataModule

ROOT = Path(__file__).parents[2]  # the repository (stages/, configs/, callbacks/, scripts/)

TINY_EXPERT = {"width": 32, "depth": 1, "heads": 2}  # the action expert's size in the stage-2 tests


# ---------------------------------------------------------------------------------------------- stage 1


def quiet_trainer(t: dict, tmp_path, max_steps: int) -> None:
    """A stage file's ``trainer`` section for a test run: ``max_steps``, a validation every 2 steps on one batch, a
    CSV logger and the run's files under ``tmp_path``, no progress bar."""
    t.update(
        max_steps=max_steps,
        val_check_interval=2,
        limit_val_batches=1,
        logger={
            "class_path": "lightning.pytorch.loggers.CSVLogger",
            "init_args": {"save_dir": str(tmp_path)},
        },
        enable_progress_bar=False,
        default_root_dir=str(tmp_path),
    )


def stage1_datamodule(data, name="shapes", **kw):
    """A VQA data module over ``data``/train, validating on ``data``/val under ``name``."""
    kw = {"batch_size": 8, "val_batch_size": 16, "num_workers": 0, "samples_per_epoch": 64, **kw}
    return VQADataModule(
        train=[Source(str(data / "train"))], val=[Source(str(data / "val"), name=name)], **kw
    )


def stage1_yaml(tmp_path, shapes, max_steps, robot=None, **model):
    """stages/de_sft.yaml as shipped, pointed at tiny data and a temporary run directory.

    ``robot``: a robot VQA set with states (its train / val splits join the data and the state token stays on);
    without it the state token is off (``state_dim`` 0). ``model``: more of the model's init arguments. Written to
    ``tmp_path/de_sft-<max_steps>.yaml``, checkpoints under ``tmp_path/ckpt`` every 2 steps."""
    cfg = yaml.safe_load((ROOT / "stages" / "de_sft.yaml").read_text())
    t = cfg["trainer"]
    quiet_trainer(t, tmp_path, max_steps)
    t["callbacks"][0]["init_args"].update(dirpath=str(tmp_path / "ckpt"), every_n_train_steps=2)
    t["callbacks"][2]["init_args"] = {"meteor": False}
    d = cfg["data"]["init_args"]
    d.update(
        train=[{"shards": str(shapes / "train")}],
        val=[{"shards": str(shapes / "val"), "name": "shapes"}],
        num_workers=0,
        samples_per_epoch=32,
    )
    if robot is not None:  # the shipped YAML's state token needs robot samples with states
        d["train"].append({"shards": str(robot / "train")})
        d["val"].append({"shards": str(robot / "val"), "name": "robot"})
    else:
        d["state_dim"] = 0
        cfg["model"]["init_args"]["model_overrides"] = {"state_dim": 0}
    cfg["model"]["init_args"].update(total_steps=8, **model)
    path = tmp_path / f"de_sft-{max_steps}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def fit_cli(tmp_path, shapes, max_steps, *extra, robot=None, **model):
    """``motvla fit`` on :func:`stage1_yaml`'s file, with the command-line arguments ``extra``."""
    main(["fit", "--config", str(stage1_yaml(tmp_path, shapes, max_steps, robot, **model)), *extra])


# ---------------------------------------------------------------------------------------------- stage 2


def stage2_trainer(root, max_steps, **kw):
    """A quiet CPU Trainer (conftest's ``make_trainer``) with no sanity validation and, unless asked, no
    checkpoints."""
    kw.setdefault("enable_checkpointing", False)
    return make_trainer(root, max_steps, num_sanity_val_steps=0, **kw)


def stage2_datamodule(train, val=None, **kw):
    """An episode data module over ``train`` (and ``val``; either a list for a mixture of tasks): batches of 8 windows of 2 observations and 4 actions,
    32 windows an epoch, in this process; ``kw`` overrides those and sets the others."""
    kw = {
        "batch_size": 8,
        "num_workers": 0,
        "samples_per_epoch": 32,
        "obs_horizon": 2,
        "action_horizon": 4,
        **kw,
    }

    def spec(x):  # a shard set, or a list of them (a mixture of tasks)
        return x if isinstance(x, list) or x is None else str(x)

    return EpisodeDataModule(spec(train), spec(val), **kw)


def stage2_yaml(tmp_path, data, stage1, max_steps, name="ae_dp.yaml", **model):
    """A shipped stage-2 YAML pointed at tiny data, a tiny expert and a temporary run directory.

    ``data``: episodes under ``train`` and ``val``, read with the online h^DE of ``stage1`` (a stage-1 checkpoint);
    ``model``: more of the model's init arguments. Written to ``tmp_path/<name>-<max_steps>``, checkpoints under
    ``tmp_path/ckpt`` every 2 steps."""
    cfg = yaml.safe_load((ROOT / "stages" / name).read_text())
    t = cfg["trainer"]
    quiet_trainer(t, tmp_path, max_steps)
    t["callbacks"] = [c for c in t["callbacks"] if "RolloutEvaluation" not in c["class_path"]]
    t["callbacks"][0]["init_args"].update(dirpath=str(tmp_path / "ckpt"), every_n_train_steps=2)
    d = cfg["data"]["init_args"]
    # the online h^DE path (the shipped file reads a feature cache, covered by the cache test)
    d.update(train=str(data / "train"), val=str(data / "val"), num_workers=0, samples_per_epoch=16, batch_size=4,
             use_hde=False, prompt_choice="random")  # fmt: skip
    cfg["model"]["init_args"]["hde"] = "online"
    init = cfg["model"]["init_args"]
    init.update(
        backbone_ckpt=str(stage1), total_steps=8, expert={**init.get("expert", {}), **TINY_EXPERT}, **model
    )
    path = tmp_path / f"{name}-{max_steps}"
    path.write_text(yaml.safe_dump(cfg))
    return path
