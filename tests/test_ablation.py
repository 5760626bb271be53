"""`motvla ablate`: the table from a grid's outputs, and a small grid through every variant's stages (resumable)."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from helpers.grid import run_without_meteor, write_grid_data
from motvla.experiments.ablation import VARIANTS, Grid, collect, markdown, wilson, write_table
from motvla.experiments.steps import StepRunner


def _test_metrics(path, general, motion, digest, fast=None):
    """A test's result as ReasoningMetrics writes it: [correct, total] tokens per source (the general set's are
    split over shapes and scenes, 100 target tokens each) and a digest per source."""
    path.mkdir(parents=True, exist_ok=True)
    tokens = {"slow/shapes": [round(100 * general), 100], "slow/scenes": [round(100 * general), 100],
              "slow/motion": [round(100 * motion), 100]}  # fmt: skip
    if fast is not None:
        tokens.update({"fast/shapes": [round(100 * fast[0]), 100], "fast/scenes": [0, 100],
                       "fast/motion": [round(100 * fast[1]), 100]})  # fmt: skip
    digests = {k: f"{digest}-{k}" for k in tokens}
    (path / "test_metrics.json").write_text(
        json.dumps({"metrics": {}, "tokens": tokens, "prediction_digest": digests})
    )


def _eval(path, successes):
    path.mkdir(parents=True, exist_ok=True)
    eps = [
        {"seed": i, "success_once": s, "success_at_end": False, "error": None}
        for i, s in enumerate(successes)
    ]
    res = {"env_id": "StackCube-v1", "episodes": len(eps), "success_once": float(np.mean(successes)),
           "success_at_end": 0.0, "errors": 0, "per_episode": eps}  # fmt: skip
    (path / "results.json").write_text(json.dumps([res]))


def test_the_table_reads_what_each_variant_ran(tmp_path):
    _test_metrics(tmp_path / "stage0" / "test", 0.95, 0.05, "s0")
    _test_metrics(tmp_path / "motvla" / "before", 0.95, 0.05, "s0", fast=(0.0, 0.0))
    _test_metrics(tmp_path / "motvla" / "after", 0.95, 0.05, "s0", fast=(0.9, 0.92))
    _test_metrics(tmp_path / "finetuned" / "before", 0.95, 0.05, "s0", fast=(0.0, 0.0))
    _test_metrics(tmp_path / "finetuned" / "after", 0.70, 0.90, "changed", fast=(0.9, 0.95))
    _eval(tmp_path / "motvla" / "eval", [True] * 30 + [False] * 70)
    (tmp_path / "motvla" / "stage1").mkdir(parents=True)
    (tmp_path / "motvla" / "stage1" / ".done.json").write_text(json.dumps({"argv": [], "seconds": 600.0}))
    res = collect(tmp_path, ("generalist_only", "motvla", "finetuned", "dp"))
    rows = res["rows"]
    assert rows["generalist_only"]["slow_general"] == 0.95 and "fast_general" not in rows["generalist_only"]
    assert (
        rows["motvla"]["generalist_unchanged"] is True and rows["finetuned"]["generalist_unchanged"] is False
    )
    assert rows["finetuned"]["slow_general_before"] == 0.95 and rows["finetuned"]["slow_general"] == 0.70
    # the general set pools shapes and scenes (fast: 90 of 100 shapes tokens, none of the scenes' 100)
    assert rows["motvla"]["fast_general"] == 0.45 and rows["motvla"]["fast_shapes"] == 0.9
    assert rows["motvla"]["success"] == 0.3 and rows["motvla"]["success_ci"] == wilson(30, 100)
    assert rows["dp"] == {}
    assert res["seconds"] == {"motvla/stage1": 600.0}
    md = markdown(res)
    assert "0.30 [0.22, 0.40] (n=100)" in md and "(paper 0.78)" in md
    assert "yes (bit-identical)" in md and "| no |" in md.replace(" (paper: N/A)", "")
    # the action expert row: trained where stage 2 ran (motvla's eval), not run elsewhere
    assert "| Component | Action expert | not run | fine-tuned | not run | not run |" in md
    write_table(tmp_path, res)
    assert (tmp_path / "ablation.png").stat().st_size > 10_000 and (tmp_path / "ablation.md").is_file()


def test_a_finished_step_whose_outputs_are_gone_runs_again(tmp_path):
    """#33: a step's .done.json records what later steps read (here its results.json); deleting that output, or
    a .done.json that cannot be read, runs the step again instead of trusting the record."""
    ran = []

    def run(argv):  # the pipeline's hook for how a command runs (a subprocess by default)
        ran.append(argv)
        out = Path(argv[argv.index("--out") + 1])
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text("[]")

    lines = []
    r = StepRunner(out=tmp_path, run=run, log=lines.append)
    step = tmp_path / "v" / "eval"
    argv = ["evaluate", "x.ckpt", "--out", str(step)]
    r.step("v", "eval", argv)
    r.step("v", "eval", argv)
    assert len(ran) == 1  # finished: skipped
    assert json.loads((step / ".done.json").read_text())["outputs"] == [
        str((step / "results.json").resolve())
    ]
    (step / "results.json").unlink()
    r.step("v", "eval", argv)
    assert len(ran) == 2 and "are gone: running it again" in lines[-2]
    (step / ".done.json").write_text("{cut")
    r.step("v", "eval", argv)
    assert len(ran) == 3 and "record is unreadable" in lines[-2]


def test_the_grid_table_names_a_hand_edited_result(tmp_path):
    _eval(tmp_path / "motvla" / "eval", [True, False])
    f = tmp_path / "motvla" / "eval" / "results.json"
    res = json.loads(f.read_text())
    res[0]["per_episode"] = res[0]["per_episode"][:1]
    f.write_text(json.dumps(res))
    with pytest.raises(ValueError, match=r"'per_episode' holds 1 records for 2 episodes"):
        collect(tmp_path, ("motvla",))
    _test_metrics(tmp_path / "motvla" / "after", 0.9, 0.9, "d")
    (tmp_path / "motvla" / "after" / "test_metrics.json").write_text("[1, 2")
    with pytest.raises(ValueError, match=r"cannot read the reasoning test's metrics .*test_metrics\.json"):
        collect(tmp_path, ("motvla",))


def test_wilson_interval_is_the_textbook_one():
    lo, hi = wilson(0, 100)  # at zero the interval still has width (the normal approximation gives [0, 0])
    assert lo == 0.0 and 0.03 < hi < 0.04
    lo, hi = wilson(50, 100)
    assert abs(lo - 0.4038) < 1e-3 and abs(hi - 0.5962) < 1e-3


def test_a_variant_outside_the_grid_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"unknown variants \['bagel'\]"):
        Grid(out=tmp_path, variants=("bagel",))()


# ---------------------------------------------------------------------- a small grid, end to end


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    """The layout of `motvla data default` with synthetic demos (both tasks' privileged layouts)."""
    # short held-out episodes: the grid scores all of it 7 times
    return write_grid_data(tmp_path_factory.mktemp("grid_data"), val_frames=8)


@pytest.mark.slow
def test_a_small_grid_runs_every_variant_through_its_stages_and_resumes(data_root, tmp_path):
    ran = []
    run = run_without_meteor(ran)

    csv = f"trainer.logger={{class_path: lightning.pytorch.loggers.CSVLogger, init_args: {{save_dir: {tmp_path}/csv}}}}"
    small = (csv, "trainer.limit_val_batches=1", "data.init_args.num_workers=0",
             "data.init_args.batch_size=4", "data.init_args.samples_per_epoch=16",
             "model.init_args.warmup_steps=1")  # a full learning rate from the first step  # fmt: skip
    grid = Grid(out=tmp_path / "grid", data=str(data_root), stage0_steps=2, stage1_steps=2, stage2_steps=2,
                episodes=0, overrides=small, run=run, log=lambda s: None)  # fmt: skip
    res = grid()
    kinds = [(a[0], a[1]) if a[0] == "data" else a[0] for a in ran]
    # stage 0 (fit + test); three stage-1 variants (fit, before, after); four feature caches of two splits; five
    # stage-2 fits
    assert kinds.count("fit") == 1 + 3 + 5 and kinds.count("test") == 1 + 3 * 2
    assert kinds.count(("data", "cache-features")) == 4 * 2
    rows = res["rows"]
    for name in ("scratch", "motvla", "finetuned"):
        # the table's figure is the pooled token accuracy the variant's `motvla test` wrote, over a scored set
        m = json.loads((tmp_path / "grid" / name / "after" / "test_metrics.json").read_text())["tokens"]
        for key, sources in (
            ("fast_motion", ("fast/motion",)),
            ("slow_general", ("slow/shapes", "slow/scenes")),
        ):
            correct, total = (sum(m[s][i] for s in sources if s in m) for i in (0, 1))
            assert total > 0 and rows[name][key] == pytest.approx(correct / total), (name, key)
    assert rows["motvla"]["generalist_unchanged"] is True  # frozen: the same predictions, sample by sample
    assert rows["finetuned"]["generalist_unchanged"] is False  # trained (on the motion steps as dialogue too)
    assert (
        rows["generalist_only"]["slow_general"] is not None and "fast_general" not in rows["generalist_only"]
    )
    for name in VARIANTS:
        assert (tmp_path / "grid" / name / "stage2" / "checkpoints" / "last.ckpt").is_file(), name
    cached = json.loads(
        (tmp_path / "grid" / "generalist_only" / "features" / "train" / "manifest.json").read_text()
    )
    assert cached["features"]["conditioning"] == "generalist"
    assert cached["features"]["backbone"]["stage"] == "generalist_pretrain"
    assert (tmp_path / "grid" / "ablation.md").is_file() and (tmp_path / "grid" / "ablation.png").is_file()
    # a rerun resumes: every step is done, nothing runs again
    ran.clear()
    grid()
    assert ran == []
    # the generalist-only policy reasons as its cache was written: the generalist's hidden states, no motion step
    from motvla.data.shards import read_episodes
    from motvla.inference.policy import Policy

    policy = Policy.from_checkpoint(
        tmp_path / "grid" / "generalist_only" / "stage2" / "checkpoints" / "last.ckpt"
    )
    assert policy.spec.conditioning == "generalist"
    ep = next(iter(read_episodes(tmp_path / "grid" / "generalist_only" / "features" / "val")))
    h, mask, text = policy.reason(ep.rgb[0])
    assert text == "" and h.shape[1:] == ep.hde.shape[1:] and bool(mask.all())
    # float16 in the cache: within its rounding of the largest value
    assert (
        np.abs(h[0].float().numpy() - ep.hde[0].astype(np.float32)).max()
        <= 2e-3 * np.abs(ep.hde[0]).max() + 1e-3
    )


def test_every_variants_stage_files_parse(tmp_path, capsys):
    """A dry run writes each step's stage file without running it; each parses as its stage's LightningCLI
    config (classes, arguments and types checked) and reads the variant's own settings."""
    import yaml

    from motvla.cli import main

    res = Grid(out=tmp_path / "grid", dry_run=True, log=lambda s: None)()
    names = {p.rsplit("/", 1)[1] for p in res["configs"]}
    assert {"stage0-fit.yaml", "stage0-test.yaml", "dp-stage2.yaml", "generalist_only-stage2.yaml"} <= names
    for v in ("scratch", "motvla", "finetuned"):
        assert {f"{v}-stage1.yaml", f"{v}-before.yaml", f"{v}-after.yaml", f"{v}-stage2.yaml"} <= names
    assert not (tmp_path / "grid" / "stage0" / "fit" / ".done.json").exists()  # nothing ran
    for path in res["configs"]:
        sub = "test" if path.endswith(("-test.yaml", "-before.yaml", "-after.yaml")) else "fit"
        with pytest.raises(SystemExit) as e:
            main([sub, "--config", path, "--print_config"])
        assert e.value.code in (0, None), path
    cfg = lambda n: yaml.safe_load((tmp_path / "grid" / "configs" / n).read_text())  # noqa: E731
    m = cfg("motvla-stage1.yaml")["model"]["init_args"]
    assert m["preset"] is None and m["generalist_ckpt"].endswith("stage0/fit/checkpoints/last.ckpt")
    assert m["model_overrides"]["state_dim"] == 0 and m["variant"] == "expert"
    ft = cfg("finetuned-stage1.yaml")
    assert (
        ft["model"]["init_args"]["variant"] == "generalist"
        and ft["model"]["init_args"]["slow_loss_weight"] == 1.0
    )
    assert [s["answer_mode"] for s in ft["data"]["init_args"]["train"] if "answer_mode" in s] == [
        "slow",
        "slow",
    ]
    assert cfg("scratch-stage1.yaml")["model"]["init_args"]["variant"] == "scratch"
    assert cfg("dp-stage2.yaml")["model"]["init_args"]["hde"] == "none"
    assert cfg("generalist_only-stage2.yaml")["data"]["init_args"]["train"].endswith(
        "generalist_only/features/train"
    )
    assert cfg("motvla-stage1.yaml")["trainer"]["logger"]["init_args"]["group"] == "motvla"


def test_stage_files_come_from_the_working_directory_then_the_checkout(tmp_path, monkeypatch):
    """The grid and the table read the shipped stage files from the directory the command runs in, else from the
    checkout beside the package (a snapshot of src/ elsewhere on PYTHONPATH used to look for /tmp/stages)."""
    from motvla.experiments.steps import ROOT, stage_path

    monkeypatch.chdir(tmp_path)
    assert stage_path("de_sft") == ROOT / "stages" / "de_sft.yaml"
    (tmp_path / "stages").mkdir()
    (tmp_path / "stages" / "de_sft.yaml").write_text("trainer: {}\n")
    assert stage_path("de_sft") == tmp_path / "stages" / "de_sft.yaml"
    with pytest.raises(
        FileNotFoundError, match=r"no stages/nope.yaml in .*run the command from the motvla checkout"
    ):
        stage_path("nope")


def test_overrides_apply_to_every_stage_file_or_to_those_a_pattern_names(tmp_path):
    # the table's --set: a stage-2 option set on every file would reach stage 1's file too, which refuses it
    runner = StepRunner(
        out=tmp_path, overrides=("trainer.max_steps=7", "*-motvla:model.init_args.expert.hde_global=true")
    )

    def written(variant, step):
        return yaml.safe_load(
            runner.write_config({"trainer": {}, "model": {"init_args": {}}}, variant, step).read_text()
        )

    motvla, stage1 = written("PickCubeChoice-v1", "motvla"), written("stage1", "fit")
    assert motvla["trainer"]["max_steps"] == 7 == stage1["trainer"]["max_steps"]
    assert motvla["model"]["init_args"]["expert"] == {"hde_global": True}
    assert (
        "expert" not in stage1["model"]["init_args"] and "expert" not in written("PickCube-v1", "dp")["model"]
    )
    with pytest.raises(ValueError, match=r"\[PATTERN:\]key=value"):
        StepRunner(out=tmp_path, overrides=("no-value",)).write_config({}, "a", "b")
