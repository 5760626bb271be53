"""The manipulation table (the paper's Table 2 in miniature): results read back, intervals, the markdown and the
figure, the command, and bad input named."""

import json

import pytest

from conftest import flat
from helpers.grid import run_without_meteor, write_grid_data
from motvla.cli import main
from motvla.experiments.manipulation import collect, markdown, read_results, write
from motvla.sim.intervals import newcombe, wilson
from motvla.sim.rollout import summarize


def _results(d, per_task):
    """An evaluation's --out directory as `motvla evaluate` writes it: one summary per task."""
    runs = []
    for task, (k, n) in per_task.items():
        eps = [{"seed": 1_000_000 + i, "success_once": i < k, "success_at_end": i < k, "steps": 5,
                "clipped_steps": 0, "error": None} for i in range(n)]  # fmt: skip
        r = summarize(task, eps, 1.0, [])
        r.pop("videos")
        runs.append(r)
    d.mkdir(parents=True)
    (d / "results.json").write_text(json.dumps(runs))
    return d


def test_newcombe_interval_is_the_textbook_one():
    # Newcombe (1998), Table II, example (a): 56/70 - 48/80 = 0.2, method 10 interval [0.0524, 0.3339]
    d, lo, hi = newcombe(56, 70, 48, 80)
    assert (
        d == pytest.approx(0.2)
        and lo == pytest.approx(0.0524, abs=5e-4)
        and hi == pytest.approx(0.3339, abs=5e-4)
    )
    d, lo, hi = newcombe(0, 100, 0, 100)
    assert d == 0 and lo < 0 < hi  # no successes on either side: the interval still has width


def test_table_of_two_methods_with_the_paper_beside(tmp_path):
    motvla = _results(tmp_path / "m", {"StackCube-v1": (60, 100), "PullCubeTool-v1": (30, 100)})
    dp = _results(tmp_path / "d", {"StackCube-v1": (40, 100)})
    t = collect({"MoTVLA": motvla, "DP": dp})
    stack = t["tasks"]["StackCube-v1"]
    assert stack["MoTVLA"]["success_once"] == 0.6 and stack["MoTVLA"]["ci"] == wilson(60, 100)
    md = markdown(t)
    row = next(line for line in md.splitlines() if "Cube Stacking" in line)
    d, lo, hi = newcombe(60, 100, 40, 100)
    assert (
        "(paper 0.79)" in row
        and "(paper 0.58)" in row
        and f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}] (paper +0.21)" in row
    )
    pull = next(line for line in md.splitlines() if "L-Tool Pull" in line)
    assert "not run (paper 0.48)" in pull  # DP was not evaluated on it
    out = write(tmp_path / "table", t)
    assert (out / "table.md").read_text() == md and (out / "table.png").stat().st_size > 0
    assert json.loads((out / "table.json").read_text())["methods"] == ["MoTVLA", "DP"]


def test_the_table_command_and_bad_results_named(tmp_path, capsys):
    m = _results(tmp_path / "m", {"StackCube-v1": (5, 10)})
    main(["table", "--results", json.dumps({"MoTVLA": str(m)}), "--out", str(tmp_path / "t")])
    assert "Cube Stacking" in capsys.readouterr().out and (tmp_path / "t" / "table.png").exists()
    with pytest.raises(FileNotFoundError, match="motvla evaluate"):
        read_results(tmp_path / "nowhere")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "results.json").write_text("{not json")
    with pytest.raises(ValueError, match="not the JSON"):
        read_results(tmp_path / "bad")


@pytest.mark.parametrize(
    ("edit", "said"),
    [
        (lambda r: r.pop("per_episode"), r"'per_episode' holds 'NoneType' for 10 episodes"),
        (lambda r: r.update(episodes="10"), r"'episodes' is '10', not a count"),
        (lambda r: r.update(episodes=0, per_episode=[]), r"'episodes' is 0, not a count of at least 1"),
        (
            lambda r: r["per_episode"][3].pop("success_at_end"),
            r"per_episode\[3\] has no boolean 'success_at_end'",
        ),
    ],
    ids=["no per_episode", "episodes a string", "zero episodes", "a flag missing"],
)
def test_a_hand_edited_result_is_named_not_tabulated(tmp_path, capsys, edit, said):
    """#33: a results.json edited by hand (or cut) is refused naming the key, where the table printed a traceback
    or, for zero episodes, a figure with a nan interval."""
    m = _results(tmp_path / "m", {"StackCube-v1": (5, 10)})
    runs = json.loads((m / "results.json").read_text())
    edit(runs[0])
    (m / "results.json").write_text(json.dumps(runs))
    with pytest.raises(SystemExit) as e:
        main(["table", "--results", json.dumps({"MoTVLA": str(m)}), "--out", str(tmp_path / "t")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "result 0 (StackCube-v1)" in err, err
    assert __import__("re").search(said, err), err


# ---------------------------------------------------------------------- the whole table, one command


def _leaves(d, prefix=""):
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_leaves(v, f"{prefix}{k}."))
        return out
    if isinstance(d, list):
        out = {}
        for i, v in enumerate(d):
            out.update(_leaves(v, f"{prefix}{i}."))
        return out
    return {prefix[:-1]: d}


def test_table_run_writes_per_task_stage_files_that_differ_only_in_the_conditioning(tmp_path, capsys):
    import yaml

    main(["table", "--run", "true", "--dry_run", "true", "--out", str(tmp_path / "own"), "--tasks",
          "[PickCube-v1, PickCubeChoice-v1]"])  # fmt: skip
    capsys.readouterr()
    # the stage 1 it trains learns every row's motion steps (the steering task's too), each source once
    stage1 = yaml.safe_load((tmp_path / "own" / "configs" / "stage1-fit.yaml").read_text())["data"][
        "init_args"
    ]
    train = [s["shards"] for s in stage1["train"]]
    assert "data/default/maniskill/PickCubeChoice-v1/vqa/train" in train and len(train) == len(set(train))
    assert {
        "shards": "data/default/maniskill/PickCubeChoice-v1/vqa/val",
        "name": "robot/PickCubeChoice-v1",
    } in stage1["val"]
    main(["table", "--run", "true", "--dry_run", "true", "--out", str(tmp_path), "--backbone", "stage1.ckpt",
          "--tasks", "[PickCube-v1, StackCube-v1, PickCubeChoice-v1]"])  # fmt: skip
    printed = capsys.readouterr().out
    for task in ("PickCube-v1", "StackCube-v1", "PickCubeChoice-v1"):
        a = yaml.safe_load((tmp_path / "configs" / f"{task}-motvla.yaml").read_text())
        # the steering task's MoTVLA reads the named cube through the target token: the robot state, the privileged
        # state's robot-and-goal part, the red and the blue cube, the last two the candidates (DP has no words)
        expert = a["model"]["init_args"]["expert"]
        token = {k: expert.pop(k) for k in ("state_split", "target_parts") if k in expert}
        assert token == (
            {"state_split": [25, 29, 13, 13], "target_parts": [2, 3]} if "Choice" in task else {}
        )
        a = _leaves(a)
        b = _leaves(yaml.safe_load((tmp_path / "configs" / f"{task}-dp.yaml").read_text()))
        assert a.keys() == b.keys()
        differ = {k for k in a if a[k] != b[k]}
        # the run's directories and names say which method it is, and nothing else of the trainer differs
        names = {
            k for k in differ if k.startswith("trainer.") and str(a[k]).replace("motvla", "dp") == str(b[k])
        }
        assert differ - names == {"model.init_args.hde", "data.init_args.use_hde", "data.init_args.train",
                                  "data.init_args.val"}, task  # fmt: skip
        assert b["model.init_args.hde"] == "none" and a["data.init_args.train"] == str(
            tmp_path / task / "features" / "train"
        )
        assert b["data.init_args.train"] == f"data/default/maniskill/{task}/episodes/train"
    # the steering task is evaluated with each target named; the others are not
    evals = {ln.split()[3][:-1]: ln for ln in printed.splitlines() if " motvla evaluate " in ln}
    assert set(evals) == {f"{t}/eval-{m}" for t in ("PickCube-v1", "StackCube-v1", "PickCubeChoice-v1")
                          for m in ("motvla", "dp")}  # fmt: skip
    assert all(ln.endswith("--steer true") == ("Choice" in k) for k, ln in evals.items())
    main(["table", "--run", "true", "--dry_run", "true", "--out", str(tmp_path / "paper"), "--backbone", "s.ckpt",
          "--tasks", "[PickCubeChoice-v1]", "--target_token", "false"])  # fmt: skip
    paper = yaml.safe_load((tmp_path / "paper" / "configs" / "PickCubeChoice-v1-motvla.yaml").read_text())
    assert not {"state_split", "target_parts"} & set(paper["model"]["init_args"]["expert"])


def test_table_run_refuses_what_it_cannot_run(tmp_path):
    from motvla.cli.experiments import table

    with pytest.raises(ValueError, match="drop --results"):
        table(results={"MoTVLA": "x"}, run=True, out=str(tmp_path))
    with pytest.raises(ValueError, match="or --run"):
        table(out=str(tmp_path))
    with pytest.raises(ValueError, match="no motion decomposition for 'Nope-v1'"):
        table(run=True, dry_run=True, tasks=["Nope-v1"], out=str(tmp_path))
    (tmp_path / "maniskill" / "PickCube-v1").mkdir(parents=True)
    (tmp_path / "maniskill" / "PickCube-v1" / "summary.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="drop --backbone to train one"):
        table(run=True, backbone=str(tmp_path / "none.ckpt"), tasks=["PickCube-v1"], data=str(tmp_path),
              out=str(tmp_path / "t"))  # fmt: skip


def test_steering_section_of_the_table(tmp_path):
    from motvla.sim.rollout import summarize

    eps = []
    for target, placed in (("red", ["red"] * 8 + ["blue"] * 2), ("blue", ["blue"] * 9 + [None])):
        for i, p in enumerate(placed):
            eps.append({"seed": 1_000_000 + i, "success_once": p == target, "success_at_end": False, "steps": 5,
                        "clipped_steps": 0, "error": None, "target": target, "placed": [p] if p else []})  # fmt: skip
    r = summarize("PickCubeChoice-v1", eps, 1.0, [])
    r.pop("videos")
    assert r["steering"]["red"]["follows"] == 0.8 and r["steering"]["blue"]["follows"] == 1.0
    assert r["steering"]["blue"]["some_object_placed"] == 9
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "results.json").write_text(json.dumps([r]))
    md = markdown(collect({"MoTVLA": [tmp_path / "m"]}))
    lo, hi = wilson(8, 10)
    assert f"| PickCubeChoice-v1 | MoTVLA | red | 0.80 (n=10) | 10 | 0.80 [{lo:.2f}, {hi:.2f}] |" in md
    with pytest.raises(ValueError, match="two results for PickCubeChoice-v1"):
        collect({"MoTVLA": [tmp_path / "m", tmp_path / "m"]})


@pytest.mark.sim
@pytest.mark.slow
def test_table_run_end_to_end_from_real_rollouts_of_tiny_policies_and_resumes(tmp_path):
    """Two tasks x two methods, each trained 2 steps on synthetic demos and rolled out in ManiSkill on 2 seeds: the
    table and the figure are written from those rollouts, and a rerun runs nothing."""
    pytest.importorskip("mani_skill")
    from motvla.experiments.manipulation import TableRun

    data = write_grid_data(tmp_path / "data")
    for env_id in ("PickCube-v1", "StackCube-v1"):
        (data / "maniskill" / env_id / "summary.json").write_text(
            "{}"
        )  # the demos are complete: none generated
    ran = []
    run = run_without_meteor(ran)
    csv = f"trainer.logger={{class_path: lightning.pytorch.loggers.CSVLogger, init_args: {{save_dir: {tmp_path}/csv}}}}"
    small = (csv, "trainer.limit_val_batches=1", "data.init_args.num_workers=0", "data.init_args.batch_size=4",
             "data.init_args.samples_per_epoch=16", "model.init_args.warmup_steps=1")  # fmt: skip
    tr = TableRun(out=tmp_path / "table", data=str(data), tasks=("PickCube-v1", "StackCube-v1"), stage1_steps=2,
                  stage2_steps=2, episodes=2, workers=1, overrides=small, run=run, log=lambda s: None)  # fmt: skip
    t = tr()
    kinds = [a[0] if a[0] != "data" else a[1] for a in ran]
    assert kinds.count("fit") == 1 + 2 * 2 and kinds.count("cache-features") == 2 * 2
    assert kinds.count("evaluate") == 4 and "maniskill" not in kinds
    for task in ("PickCube-v1", "StackCube-v1"):
        for m in ("MoTVLA", "DP"):
            c = t["tasks"][task][m]
            assert c["episodes"] == 2 and c["errors"] == 0
            res = json.loads((tmp_path / "table" / task / f"eval-{m.lower()}" / "results.json").read_text())
            # the cell is the rollouts' own rate: the episodes that succeeded at some step, of the two
            assert c["success_once"] == sum(bool(e["success_once"]) for e in res[0]["per_episode"]) / 2
            assert [e["seed"] for e in res[0]["per_episode"]] == [1_000_000, 1_000_001]
            assert all(e["steps"] > 0 for e in res[0]["per_episode"])  # rolled out in the simulator
    md = (tmp_path / "table" / "table.md").read_text()
    assert "Cube Stacking (StackCube-v1)" in md and "(paper 0.79)" in md and "MoTVLA - DP" in md
    assert (tmp_path / "table" / "table.png").stat().st_size > 5_000
    assert set(t["seconds"]) >= {"stage1/fit", "StackCube-v1/motvla", "PickCube-v1/eval-dp"}
    ran.clear()
    tr()
    assert ran == []


def test_several_checkpoints_of_a_task_are_columns_named_by_checkpoint(tmp_path):
    """``motvla evaluate '[a.ckpt, b.ckpt]'`` writes one result per checkpoint and task: the table shows each (it used
    to keep the last one only, silently)."""
    d = _results(tmp_path / "m", {"StackCube-v1": (20, 100), "PickCube-v1": (50, 100)})
    runs = json.loads((d / "results.json").read_text())
    later = json.loads(json.dumps(runs[0]))
    later["per_episode"] = [dict(e, success_once=e["seed"] < 1_000_060) for e in later["per_episode"]]
    runs[0]["checkpoint"], later["checkpoint"] = (
        "runs/x/checkpoints/step001000.ckpt",
        "runs/x/checkpoints/last.ckpt",
    )
    (d / "results.json").write_text(json.dumps([runs[0], later, runs[1]]))
    dp = _results(tmp_path / "d", {"StackCube-v1": (40, 100)})
    t = collect({"MoTVLA": d, "DP": dp})
    assert t["methods"] == ["MoTVLA @ step001000", "MoTVLA @ last", "MoTVLA", "DP"]
    stack = t["tasks"]["StackCube-v1"]
    assert (
        stack["MoTVLA @ step001000"]["success_once"] == 0.2 and stack["MoTVLA @ last"]["success_once"] == 0.6
    )
    assert (
        t["tasks"]["PickCube-v1"]["MoTVLA"]["success_once"] == 0.5
    )  # one checkpoint of it: the method's name
    row = next(line for line in markdown(t).splitlines() if "Cube Stacking" in line)
    # each checkpoint beside the paper's MoTVLA figure, and the plain column (PickCube's) not run on this task
    assert row.count("(paper 0.79)") == 3 and "not run (paper 0.79)" in row
    runs[0].pop("checkpoint")
    (d / "results.json").write_text(json.dumps([runs[0], later]))
    with pytest.raises(ValueError, match="name no distinct checkpoint"):
        collect({"MoTVLA": d})


def test_the_visual_recipe_variants_differ_from_the_shipped_file_only_in_their_part(tmp_path, monkeypatch):
    """benchmarks/visual_recipe.py's stage files: each is stages/ae_dp.yaml with the run redirected, the cache as
    data, the rollout callbacks out (evaluation is its own step), and exactly its variant's keys changed; a variant
    that changed anything else would not measure its one part."""
    import importlib.util
    import sys
    from pathlib import Path

    import yaml

    root = Path(__file__).parents[1]
    spec = importlib.util.spec_from_file_location("visual_recipe", root / "benchmarks" / "visual_recipe.py")
    vr = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "visual_recipe", vr)
    spec.loader.exec_module(vr)
    ckpt = tmp_path / "stage1.ckpt"
    ckpt.write_bytes(b"")
    vr.RecipeRun(out=tmp_path / "out", backbone=str(ckpt), steps=7, dry_run=True, log=lambda s: None)()

    base = flat(yaml.safe_load((tmp_path / "out" / "configs" / "recipe-fit.yaml").read_text()))
    shipped = flat(yaml.safe_load((root / "stages" / "ae_dp.yaml").read_text()))
    assert base["trainer.max_steps"] == 7 and base["data.init_args.train"] == str(
        tmp_path / "out/features/train"
    )
    assert not any("RolloutEvaluation" in str(c) for c in base["trainer.callbacks"])
    same = {
        k for k in shipped if not k.startswith(("trainer.", "data.init_args.train", "data.init_args.val"))
    }
    same -= {"model.init_args.backbone_ckpt", "model.init_args.total_steps"}
    assert {k: base.get(k) for k in same} == {k: shipped[k] for k in same}
    for name, (_, keys) in vr.VARIANTS.items():
        got = flat(yaml.safe_load((tmp_path / "out" / "configs" / f"{name}-fit.yaml").read_text()))
        assert got["trainer.max_steps"] == 7 and got["data.init_args.train"] == base["data.init_args.train"]
        changed = {
            k for k in base.keys() | got.keys() if not k.startswith("trainer.") and got.get(k) != base.get(k)
        }
        assert changed == {k for k, v in keys.items() if base.get(k) != v}, name
        assert all(got[k] == v for k, v in keys.items()), name
    # the paired comparison: 1 of 10 discordant seeds at 1/2 is the textbook two-sided binomial p of 0.0215
    assert vr.mcnemar(1, 9) == pytest.approx(0.02148, abs=1e-5) and vr.mcnemar(5, 5) == 1.0

    # the learning curve: the saved steps are played on the training seeds in the one evaluation of last.ckpt
    logs: list[str] = []
    kw = dict(
        backbone=str(ckpt), steps=2000, train_episodes=54, dry_run=True, log=logs.append, variants=("recipe",)
    )
    vr.RecipeRun(out=tmp_path / "curve", curve=(500, 1000, 2000), **kw)()
    (train,) = [line for line in logs if "recipe/eval-train" in line]
    d = tmp_path / "curve/recipe/fit/checkpoints"
    assert f"evaluate [{d}/step000500.ckpt, {d}/step001000.ckpt, {d}/last.ckpt] --episodes 54" in train
    (unseen,) = [line for line in logs if "recipe/eval-unseen" in line]
    assert f"evaluate {d}/last.ckpt --episodes 30" in unseen
    with pytest.raises(ValueError, match=r"\[750\] are not saved: the stage file saves every 500 steps"):
        vr.RecipeRun(out=tmp_path / "bad", curve=(750,), **kw)()
    assert not (tmp_path / "bad" / "recipe").exists()  # refused before the fit


def test_the_hold_still_benchmark_changes_only_the_demos(tmp_path, monkeypatch):
    """benchmarks/hold_still.py: the held demos are made from the seeds of the given data's demos (its manifests'
    counts, with --val_episodes kept), and the two stage files differ only in their data and run paths; held or
    distractor demos given as the baseline are refused."""
    import importlib.util
    import json
    import sys
    from pathlib import Path

    import yaml

    root = Path(__file__).parents[1]
    spec = importlib.util.spec_from_file_location("hold_still", root / "benchmarks" / "hold_still.py")
    hs = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "hold_still", hs)
    spec.loader.exec_module(hs)
    eps = tmp_path / "data" / "maniskill" / "PickCube-v1" / "episodes"
    for split, seeds in (("train", [0, 54]), ("val", [500_000, 500_006])):
        (eps / split).mkdir(parents=True)
        (eps / split / "manifest.json").write_text(json.dumps({"seeds": seeds, "seed_start": seeds[0]}))
    logs: list[str] = []
    hs.HoldRun(out=tmp_path / "out", data=str(tmp_path / "data"), steps=9, dry_run=True, log=logs.append)()
    (data,) = [line for line in logs if "data/hold30" in line]
    assert "--episodes 60 --val_episodes 6 --hold_steps 30" in data
    made, held = (
        flat(yaml.safe_load((tmp_path / "out" / "configs" / f"{n}-fit.yaml").read_text()))
        for n in ("as_made", "hold")
    )
    assert made["data.init_args.train"] == str(eps / "train")
    assert held["data.init_args.train"] == str(tmp_path / "out/data/PickCube-v1/episodes/train")
    assert made["trainer.max_steps"] == held["trainer.max_steps"] == 9
    differ = {k for k in made.keys() | held.keys() if made.get(k) != held.get(k)}
    assert differ == {"data.init_args.train", "data.init_args.val", "trainer.default_root_dir"} | {
        k for k in differ if k.startswith(("trainer.logger.", "trainer.callbacks"))
    }
    assert not any(k.startswith("model.") for k in differ)
    (eval_line,) = [line for line in logs if "eval/unseen" in line]
    assert (
        "as_made/fit/checkpoints/last.ckpt, " in eval_line and "hold/fit/checkpoints/last.ckpt]" in eval_line
    )
    (eps / "train" / "manifest.json").write_text(
        json.dumps({"seeds": [0, 54], "seed_start": 0, "hold_steps": 30})
    )
    with pytest.raises(ValueError, match="holds demos with hold_steps or distractors"):
        hs.HoldRun(out=tmp_path / "o2", data=str(tmp_path / "data"), dry_run=True, log=logs.append)()
