"""``motvla evaluate``: closed-loop success rates of trained policies (checkpoints, exported policies or served ones at
``ws://``) on unseen seeds of a ManiSkill task, in parallel environments, with videos."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Literal

from motvla.core.errors import ConfigError, MissingPathError
from motvla.core.names import DType


def evaluate(
    checkpoint: str | list[str],
    env: list[str] | None = None,
    episodes: int = 50,
    seed_start: int | None = None,
    max_steps: int | None = None,
    n_action_steps: int | None = None,
    reason_every: int | None = None,
    sampler: Literal["ddim", "ddpm"] | None = None,
    num_inference_steps: int | None = None,
    backbone_ckpt: str | None = None,
    videos: int = 0,
    out: str | None = None,
    workers: int = 1,
    steer: bool = False,
    training_seeds: bool = False,
    token: str | None = None,
    device: str = "auto",
    dtype: DType = "auto",
) -> list[dict]:
    """Closed-loop success of a stage-2 checkpoint on unseen ManiSkill seeds (success_once / success_at_end).

    Args:
        checkpoint: a stage-2 checkpoint (runs/ae_dp*/checkpoints/last.ckpt), or several as a list
            (``'[runs/a/checkpoints/step002000.ckpt, runs/a/checkpoints/step004000.ckpt]'``: a learning curve, or
            methods side by side), each on the same seeds; every result records its ``checkpoint``. A
            ``ws://HOST:PORT`` address evaluates the policy ``motvla serve`` serves there, exactly as a local one
            (each worker its own connection and episode state).
        env: tasks (default: the one each checkpoint was trained on).
        episodes: episodes (seeds) per task.
        seed_start: first evaluation seed (default 1,000,000, above every demonstration seed).
        max_steps: episode length (default: the task's).
        n_action_steps: actions executed per denoised chunk (default: the checkpoint's).
        reason_every: environment steps between fast-reasoning calls (default: once per chunk).
        sampler: the denoising sampler (default: the checkpoint's).
        num_inference_steps: denoising steps (default: the checkpoint's).
        backbone_ckpt: the stage-1 checkpoint (default: the one the checkpoint records).
        videos: save the first N episodes as mp4 into ``out``.
        out: write results.json, the evaluation's config.yaml and the videos here.
        workers: processes that roll out episodes in parallel (each loads the policy and gets the machine's cores
            divided among them); the per-episode results are those of one process (each episode is seeded by its
            seed).
        steer: on a language-steered task (PickCubeChoice-v1), play every seed once with each target named in the
            prompt (the paper's steerability test); the results add, per target, how often the object that reached
            the goal was the named one (``steering``).
        training_seeds: play the demos' own seeds (``seed_start`` from 0) instead of unseen ones: whether a
            policy solves the scenes it was trained on (a correctness check; the figure to report is unseen seeds).
        token: a served policy's shared token (default ``$MOTVLA_SERVE_TOKEN``).
        device: where each worker's policy acts: auto (this process's GPU, else the CPU), cpu, cuda, cuda:N.
        dtype: what it computes in: auto (bf16 where the device has it natively, else fp32), fp32, bf16, fp16.
    """
    arguments = dict(locals())  # the evaluation's config.yaml (read back with --config)
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if episodes < 1:
        raise ConfigError(f"--episodes must be >= 1 (episodes per task), got {episodes}")
    if videos < 0:
        raise ConfigError(f"--videos must be >= 0, got {videos}")
    if videos and not out:
        raise ConfigError("--videos needs --out (the directory the videos go to)")
    from contextlib import nullcontext

    from motvla.core.files import OutputLock

    # ``out`` is locked from the start: a second evaluation into it is refused before it runs, instead of
    # replacing this one's results and videos when it finishes.
    with OutputLock(out, what="motvla evaluate") if out else nullcontext():
        checkpoints = [checkpoint] if isinstance(checkpoint, str) else list(checkpoint)
        if not checkpoints:
            raise ConfigError("no checkpoint given: pass a stage-2 checkpoint or a list of them")
        served = [c for c in checkpoints if _is_url(c)]
        if served and any(
            v is not None for v in (n_action_steps, reason_every, sampler, num_inference_steps, backbone_ckpt)
        ):
            raise ConfigError(
                "a served policy's n_action_steps, reason_every, sampler, num_inference_steps and backbone are the "
                "server's: pass them to `motvla serve`, not to evaluate"
            )
        missing = [c for c in checkpoints if not _is_url(c) and not Path(c).exists()]
        if missing:  # all of them named before any is evaluated
            raise MissingPathError(
                f"no stage-2 checkpoint at {', '.join(missing)}; train one with `motvla fit --config stages/ae_dp.yaml`"
            )
        if out:  # the settings beside the results, under the lock (a second evaluation never replaces them)
            import yaml

            (Path(out) / "config.yaml").write_text(yaml.safe_dump(arguments, sort_keys=False))
        return _evaluate(checkpoints, env, episodes, seed_start, max_steps, n_action_steps, reason_every,
                         sampler, num_inference_steps, backbone_ckpt, videos, out, workers, steer,
                         training_seeds, token, device, dtype)  # fmt: skip


def _is_url(checkpoint: str) -> bool:
    return str(checkpoint).startswith(("ws://", "wss://"))


def _evaluate(
    checkpoints: list[str],
    env: list[str] | None,
    episodes: int,
    seed_start: int | None,
    max_steps: int | None,
    n_action_steps: int | None,
    reason_every: int | None,
    sampler: str | None,
    num_inference_steps: int | None,
    backbone_ckpt: str | None,
    videos: int,
    out: str | None,
    workers: int = 1,
    steer: bool = False,
    training_seeds: bool = False,
    token: str | None = None,
    device: str = "auto",
    dtype: str = "auto",
) -> list[dict]:
    # No process-wide autograd switch: Policy.act and its reasoning run under no_grad themselves.
    from functools import partial

    from motvla.core.files import temp_path
    from motvla.inference.policy import Policy
    from motvla.sim.demos import EVAL_SEED_START
    from motvla.sim.parallel import make_pool, parallel_rollout
    from motvla.sim.rollout import eval_seeds, format_results, rollout, summarize
    from motvla.sim.tasks import task

    if seed_start is None:
        seed_start = 0 if training_seeds else EVAL_SEED_START
    seeds = eval_seeds(episodes, seed_start, training_seeds)
    results = []
    pool = None
    try:
        for checkpoint in checkpoints:
            if _is_url(checkpoint):
                from motvla.serving.client import RemotePolicy

                load = partial(RemotePolicy, checkpoint, token)
            else:
                load = partial(
                    Policy.from_checkpoint,
                    checkpoint,
                    backbone_ckpt=backbone_ckpt,
                    n_action_steps=n_action_steps,
                    reason_every=reason_every,
                    sampler=sampler,
                    num_inference_steps=num_inference_steps,
                    device=device,
                    dtype=dtype,
                )
            policy = load()  # here too: a bad checkpoint fails before any worker starts
            if pool is None and workers > 1:
                pool = make_pool(workers)
            recorded = (
                [] if policy.spec is None else policy.spec.task_env_ids()
            )  # every task of a multitask one
            if not env and not recorded:
                raise ConfigError(
                    f"{checkpoint} records no task (another openpi server's policy): pass --env ENV_ID"
                )
            envs = env or recorded
            if steer and not all(task(e).targets for e in envs):
                raise ConfigError(
                    f"--steer needs language-steered tasks (with targets, e.g. PickCubeChoice-v1); {envs} has "
                    f"{[e for e in envs if not task(e).targets]} without"
                )
            for env_id in envs:
                parts = []
                for target in task(env_id).targets if steer else (None,):
                    if pool is None:
                        r = rollout(
                            policy, env_id, seeds, max_steps=max_steps, video_episodes=videos, target=target
                        )
                    else:
                        r = parallel_rollout(load, env_id, seeds, workers=workers, max_steps=max_steps,
                                             video_episodes=videos, pool=pool, target=target)  # fmt: skip
                    parts.append(r)
                res = (
                    parts[0]
                    if len(parts) == 1
                    else summarize(
                        env_id,
                        [e for r in parts for e in r["per_episode"]],
                        sum(r["seconds"] for r in parts),
                        [v for r in parts for v in r["videos"]],
                    )
                )
                res["checkpoint"] = str(checkpoint)
                results.append(res)
                _report_errors(res)
                if len(checkpoints) > 1:
                    print(f"[motvla evaluate] {checkpoint}\n{format_results([res])}", flush=True)
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    print(format_results(results))
    if out:
        d = Path(out)
        d.mkdir(parents=True, exist_ok=True)
        for r in results:
            # one checkpoint: <env>-<i>.mp4 as before; several: the checkpoint's index first
            stem = (
                r["env_id"]
                if len(checkpoints) == 1
                else f"{checkpoints.index(r['checkpoint'])}-{r['env_id']}"
            )
            for i, v in enumerate(r.pop("videos")):
                _write_video(d / f"{stem}-{i}.mp4", v)
        tmp = temp_path(d / "results.json")
        tmp.write_text(json.dumps(results, indent=2))
        tmp.replace(d / "results.json")
        print(f"[motvla evaluate] results -> {d / 'results.json'}")
    return results


def _report_errors(res: dict) -> None:
    for e in res["per_episode"]:
        if e["error"]:
            print(f"[motvla evaluate] {res['env_id']} seed {e['seed']}: {e['error']}", file=sys.stderr)


def _write_video(path, frames) -> None:
    try:
        import imageio.v2 as imageio

        imageio.mimsave(path, list(frames), fps=20)
    except Exception as e:  # no ffmpeg backend: keep the numbers, say why the video is missing
        print(f"[motvla evaluate] could not write {path}: {e}", file=sys.stderr)
