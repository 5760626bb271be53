"""The manipulation table (the paper's Table 2 in miniature): results read back, intervals, the markdown and the
figure, the command, and bad input named."""

import json

import pytest

from motvla.cli import main
from motvla.manipulation import collect, markdown, read_results, write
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
