"""``motvla ablate`` and ``motvla table``: the paper's ablation grid and its manipulation table in miniature, each a
resumable pipeline of motvla commands (:mod:`motvla.experiments`)."""

from __future__ import annotations

from pathlib import Path

from motvla.core.errors import ConfigError


def table(
    results: dict[str, str | list[str]] | None = None,
    out: str = "runs/table",
    run: bool = False,
    tasks: list[str] | None = None,
    data: str = "data/default",
    backbone: str | None = None,
    demos: int | None = None,
    distractors: int = 0,
    stage1_steps: int | None = None,
    stage2_steps: int | None = None,
    episodes: int = 100,
    workers: int = 2,
    target_token: bool = True,
    set: list[str] | None = None,
    dry_run: bool = False,
) -> None:
    """The paper's manipulation table (Table 2) in miniature: from `motvla evaluate --out` results, or (``--run``)
    made end to end, resumably.

    Args:
        results: method name -> the ``--out`` directory of its evaluation (or its results.json), or a list of them
            (one per task), e.g. ``'{MoTVLA: runs/eval/motvla, DP: runs/eval/dp}'``. The columns named MoTVLA and DP
            get the paper's figures beside ours and their difference with its 95% interval.
        out: where table.md, table.png and table.json go (with ``--run``: every step's outputs too).
        run: make the table (:class:`motvla.experiments.manipulation.TableRun`): each task's demos where missing, stage 1 unless
            ``--backbone``, each task's h^DE cache, MoTVLA and plain DP trained on the same demos with the same
            budget, each evaluated on ``--episodes`` unseen seeds; a rerun skips finished steps.
        tasks: the rows (default PickCube-v1, StackCube-v1 and the language-steered PickCubeChoice-v1).
        data: the data root; a task's demos are ``<data>/maniskill/<task>``.
        backbone: a stage-1 checkpoint to use (default: train stages/de_sft.yaml on ``data``).
        demos: demos kept for a task whose demos are missing, seeds tried until then (default 80; 300 for the peg and
            the tool).
        distractors: distractor cubes in every scene (0-5).
        stage1_steps: stage 1's training steps (``trainer.max_steps``; default: stages/de_sft.yaml's).
        stage2_steps: training steps of each task's MoTVLA and DP fits (``trainer.max_steps``; default: their stage
            files').
        episodes: evaluation seeds per task (the steering task: per target).
        workers: demo and evaluation processes.
        target_token: on a steered task, MoTVLA reads the named object through the target token (beyond the paper:
            measured 0.98 against the paper's state space's 0.06 on PickCubeChoice-v1); false = the paper's.
        set: ``key=value`` overrides (dotted keys, YAML values) for every derived stage file; ``PATTERN:key=value``
            for those whose name (``<task>-<method>``, ``stage1-fit``) matches the shell pattern, e.g.
            ``*-motvla:model.init_args.expert.hde_global=true`` for the MoTVLA column only.
        dry_run: write every step's stage file (``<out>/configs``) and print its command; run nothing.
    """
    from motvla.experiments.manipulation import TABLE_TASKS, TableRun, collect, markdown, write

    if run:
        if results:
            raise ConfigError("--run makes the results; drop --results (or drop --run to tabulate them)")
        t = TableRun(out=Path(out), data=data, tasks=tuple(tasks or TABLE_TASKS), demos=demos,
                     distractors=distractors, backbone=backbone, stage1_steps=stage1_steps,
                     stage2_steps=stage2_steps, episodes=episodes, workers=workers, target_token=target_token,
                     overrides=tuple(set or ()), dry_run=dry_run)()  # fmt: skip
        if dry_run:
            print("\n".join(t["configs"]))
            return
        print(markdown(t))
        print(f"[motvla table] -> {Path(out) / 'table.md'}, {Path(out) / 'table.png'}")
        return
    if not results:
        raise ConfigError(
            "pass --results '{MoTVLA: DIR, DP: DIR}' (evaluations to tabulate) or --run (make them)"
        )
    t = collect(results)
    d = write(out, t)
    print(markdown(t))
    print(f"[motvla table] -> {d / 'table.md'}, {d / 'table.png'}")


def ablate(
    out: str = "runs/ablation",
    data: str = "data/default",
    variants: list[str] | None = None,
    state_dim: int = 0,
    stage0_steps: int | None = None,
    stage1_steps: int | None = None,
    stage2_steps: int | None = None,
    episodes: int = 100,
    policy: bool = True,
    set: list[str] | None = None,
    dry_run: bool = False,
) -> None:
    """The paper's ablation table in miniature: the grid of variants through every stage, resumable.

    Runs stage 0 once, then for each variant stage 1, its held-out reasoning tests (before and after stage 1),
    the StackCube-v1 feature cache, stage 2 (privileged-state variant) and a closed-loop evaluation on unseen seeds;
    writes ``<out>/ablation.md`` (the table, the paper's figures beside), ``ablation.png`` and ``ablation.json``, and
    logs every run to W&B grouped by variant. Rerunning skips finished steps and resumes a cut-short fit.

    Args:
        out: the grid's directory.
        data: the data root (``motvla data default --out <data>``).
        variants: which columns (default all): generalist_only, scratch, motvla, finetuned, dp.
        state_dim: the domain expert's state token width (0: the paper's image-only expert; 25: the Panda's state).
        stage0_steps: stage 0's training steps (``trainer.max_steps``; default: stages/generalist_pretrain.yaml's).
        stage1_steps: each variant's stage-1 training steps (``trainer.max_steps``; default: stages/de_sft.yaml's).
        stage2_steps: each variant's stage-2 training steps (``trainer.max_steps``; default:
            stages/ae_dp_privileged.yaml's).
        episodes: evaluation episodes (seeds) per variant; 0 skips evaluation.
        policy: run stage 2 and the evaluation (false: the reasoning rows only).
        set: ``key=value`` overrides (dotted keys, YAML values) applied to every derived stage file, e.g.
            ``data.init_args.num_workers=0``; ``PATTERN:key=value`` to those whose name (``<variant>-<step>``)
            matches the shell pattern.
        dry_run: write every step's stage file (``<out>/configs/<variant>-<step>.yaml``) and print its command; run
            nothing.
    """
    from motvla.experiments.ablation import VARIANTS, Grid, markdown

    grid = Grid(
        out=Path(out),
        data=data,
        variants=tuple(variants or VARIANTS),
        state_dim=state_dim,
        stage0_steps=stage0_steps,
        stage1_steps=stage1_steps,
        stage2_steps=stage2_steps,
        episodes=episodes,
        policy=policy,
        overrides=tuple(set or ()),
        dry_run=dry_run,
    )
    results = grid()
    if dry_run:
        print(f"[motvla ablate] {len(results['configs'])} stage files -> {Path(out) / 'configs'}")
        return
    print(markdown(results))
    print(f"[motvla ablate] table -> {Path(out) / 'ablation.md'}, figure -> {Path(out) / 'ablation.png'}")
