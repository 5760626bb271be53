"""``motvla data maniskill``: demonstration episodes and robot VQA shards for one task.

Layout under ``<out>/<env_id>/``::

    episodes/train, episodes/val      episode shard sets (stage 2); train holds the normalisation stats
    vqa/train                         "Your meta task is: <paraphrase>" + frame -> motion step (stage 1),
                                      paraphrases cycled, the last one held out
    vqa/val                           the same on the held-out (val) episodes, canonical prompt
    vqa/val_alt                       the val episodes with the held-out paraphrase (steerability, Table 1 †)
    scenes/train, scenes/val          robot-scene descriptions of the same frames from their privileged state
                                      (general data for stage 0, :mod:`motvla.data.scenes`; no motion steps)

Train and val episodes come from disjoint seed ranges, and both lie below the evaluation seeds
(``EVAL_SEED_START``); all of them are recorded in the manifests.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from motvla.core.errors import ConfigError, SimulatorError
from motvla.core.files import OutputLock, temp_path
from motvla.data.formats import EPISODE_FORMAT, VQA_FORMAT
from motvla.data.robot_vqa import write_robot_vqa, write_scene_vqa
from motvla.data.shards import load_manifest, write_shards
from motvla.data.stats import compute_episode_stats
from motvla.sim.demos import EVAL_SEED_START, demo_maker, extra_layout
from motvla.sim.env import camera_record
from motvla.sim.tasks import task

VAL_SEED_OFFSET = 500_000
"""Validation demos use seeds from ``seed_start + VAL_SEED_OFFSET``: disjoint from the training demos."""
DEMOS_PER_SHARD = 8


def write_demos(out: Path, maker, n: int, settings: dict, until_kept: bool, max_attempts: int | None, workers: int,
                 pool: Any, desc: str, progress: bool) -> tuple[dict[str, Any], int]:  # fmt: skip
    """One split's demo shards: ``n`` seeds attempted, or with ``until_kept`` as many as it takes to keep ``n`` (the
    set is extended shard by shard, so a resumed or extended run keeps what it made). Returns (manifest, attempted)."""
    import math

    _migrate_seed_settings(out)
    whole = lambda k: DEMOS_PER_SHARD * math.ceil(k / DEMOS_PER_SHARD)  # noqa: E731
    cap = min(max_attempts or 10 * n, VAL_SEED_OFFSET)  # the training seeds never reach the validation ones
    # A set already made is read back first: it grows only if it keeps fewer than n. A new one tries whole shards
    # (a later round then adds shards instead of rewriting a partial one), but no more than n below one shard.
    made = _attempted(out, settings)
    attempts = min(made or (whole(n) if n >= DEMOS_PER_SHARD else n), cap) if until_kept else n
    while True:
        record = {"seeds": [settings["seed_start"], settings["seed_start"] + attempts],
                  **({"requested": n} if until_kept else {})}  # fmt: skip
        m = write_shards(out, maker, attempts, fmt=EPISODE_FORMAT, prefix="demo", samples_per_shard=DEMOS_PER_SHARD,
                         workers=workers, pool=pool, extra=settings, record=record, desc=desc, progress=progress)  # fmt: skip
        kept = m["num_samples"]
        if not until_kept or kept >= n:
            return m, attempts
        if attempts >= cap:
            raise SimulatorError(
                f"{desc}: kept {kept} of the {n} demos asked for after {attempts} attempts (yield "
                f"{kept / attempts:.3f}; filtered: {m['filtered']}). The demos made are kept: rerun with a larger "
                "--max_attempts to go on from them, or ask for fewer --episodes."
            )
        # the seeds the yield so far says are still needed (no spare: a round short of it costs one more small
        # round, where a spare keeps demos nobody asked for), at least one more shard, at most the cap
        more = (n - kept) * attempts / kept if kept else attempts
        grown = min(cap, whole(attempts + max(math.ceil(more), 1)))
        if progress:
            print(
                f"[motvla data] {desc}: kept {kept} of {n} in {attempts} seeds; going on to {grown}",
                flush=True,
            )
        attempts = grown


def _attempted(out: Path, settings: dict) -> int:
    """How many seeds the demo set in ``out`` has tried (its manifest's ``seeds`` range); 0 where there is none,
    or where it was made with other settings (its shards will be rewritten)."""
    try:
        m = load_manifest(out)
    except (FileNotFoundError, ValueError):
        return 0
    if any(m.get(k) != v for k, v in json.loads(json.dumps(settings)).items()) or not m.get("seeds"):
        return 0
    lo, hi = m["seeds"]
    return hi - lo


def _migrate_seed_settings(out: Path) -> None:
    """Demo shards written when their settings held ``seeds: [start, start + attempted]`` (before a set could be
    extended) hold ``seed_start`` instead, so that they stay valid: the attempted count is the manifest's alone."""
    from motvla.core.files import write_json_atomic

    for info_path in out.glob(".demo-*.info.json"):
        info = json.loads(info_path.read_text())
        st = info.get("settings", {})
        if "seeds" in st and "seed_start" not in st:
            st["seed_start"] = st.pop("seeds")[0]
            write_json_atomic(info_path, info, indent=2)


def build_task_data(
    out: str | os.PathLike,
    env_id: str,
    episodes: int,
    *,
    val_episodes: int | None = None,
    image_size: int = 64,
    seed: int = 0,
    workers: int = 2,
    vqa_stride: int = 2,
    control_mode: str | None = None,
    distractors: int = 0,
    hold_steps: int = 0,
    until_kept: bool = False,
    max_attempts: int | None = None,
    progress: bool = True,
    pool: Any = None,
) -> dict[str, Any]:
    """Plans, converts and renders ``episodes`` demos of ``env_id`` and writes episode + VQA shards.

    With ``distractors``, that many distractor cubes are in every scene (:mod:`motvla.sim.envs`) and the
    task's directory is ``<out>/<Env>-<N>Distractors-vK`` (:func:`motvla.sim.envs.distractor_env_id`); the
    manifests record the setting as ``scene``. ``hold_steps`` frames of holding still end every demo
    (:func:`motvla.sim.demos.demo_episode`; recorded in the manifests where set). Robot-scene descriptions are written for the tasks
    :mod:`motvla.data.scenes` has a layout for, with no distractors (they are not in the privileged state).

    ``until_kept``: ``episodes`` (and ``val_episodes``) count the demos *kept*: seeds are attempted, in order and in
    whole shards of :data:`DEMOS_PER_SHARD`, until that many succeeded (a few more may be kept from the last shard)
    or ``max_attempts`` per split (default 10 per demo asked for) were made, which is an error naming the yield.
    Without it they count the seeds attempted, and the failed ones are filtered. The summary reports the yield
    (kept / attempted) per split either way.

    Resumable: rerunning with the same arguments skips every shard already complete; asking for more demos (or
    ``until_kept``) extends a set and keeps its shards. ``<out>/<env_id>`` is
    locked for the whole build (each shard set in it also by :func:`write_shards`): a second build of the
    same task into the same directory is refused. Returns a summary (kept / attempted per split, seconds,
    shard sizes).
    """
    import time

    from motvla.data.scenes import LAYOUTS
    from motvla.sim.envs import check_distractors, distractor_env_id, scene_record

    spec = task(env_id)
    check_distractors(distractors)
    if hold_steps < 0:
        raise ConfigError(f"hold_steps must be >= 0, got {hold_steps}")
    control_mode = control_mode or spec.control_mode
    root = Path(out) / distractor_env_id(env_id, distractors)
    n_val = val_episodes if val_episodes is not None else max(1, round(0.1 * episodes))
    n_train = episodes - n_val
    if n_train < 1:
        raise ConfigError(f"episodes={episodes} leaves no training demos after {n_val} validation demos")
    seed_start = seed * 1_000 if seed else 0
    if seed_start + VAL_SEED_OFFSET + n_val >= EVAL_SEED_START:
        raise ConfigError(f"seed={seed} pushes demo seeds into the evaluation seeds (>= {EVAL_SEED_START})")
    with OutputLock(root, what=f"motvla data maniskill ({env_id})"):
        summary: dict[str, Any] = {"env_id": env_id}
        layout = extra_layout(env_id, distractors)
        t0 = time.perf_counter()
        for split, n, start in (("train", n_train, seed_start), ("val", n_val, seed_start + VAL_SEED_OFFSET)):
            settings = {
                "env_id": env_id,
                "split": split,
                "seed_start": start,
                "eval_seed_start": EVAL_SEED_START,
                "image_size": image_size,
                "control_mode": control_mode,
                "camera": camera_record(env_id),
                "extra_layout": layout,  # the image-mode observation beside the frames (episodes' extra)
                "steps": list(spec.steps),
                "prompts": list(spec.prompts),
                # only where set: a key added to every manifest would make the shards already written stale
                **({"targets": list(spec.targets)} if spec.targets else {}),
                **({"scene": scene_record(distractors)} if distractors else {}),
                **({"hold_steps": hold_steps} if hold_steps else {}),
            }
            maker = demo_maker(env_id, start, image_size, control_mode, distractors, hold_steps)
            m, attempted = write_demos(
                root / "episodes" / split, maker, n, settings, until_kept, max_attempts, workers, pool,
                f"{env_id} demos ({split})", progress,
            )  # fmt: skip
            kept = m["num_samples"]
            summary[split] = {"kept": kept, "attempted": attempted, "yield": round(kept / max(attempted, 1), 3),
                              "filtered": m["filtered"]}  # fmt: skip
        summary["demo_seconds"] = round(time.perf_counter() - t0, 1)
        stats = compute_episode_stats(root / "episodes" / "train", progress=False)["state"]
        last = len(spec.prompts) - 1
        train_prompts = list(range(last)) if last > 0 else [0]
        ep_train, ep_val = root / "episodes" / "train", root / "episodes" / "val"
        write_robot_vqa(ep_train, root / "vqa" / "train", vqa_stride, train_prompts, progress, stats)
        write_robot_vqa(ep_val, root / "vqa" / "val", vqa_stride, [0], progress, stats)
        if last > 0:
            write_robot_vqa(ep_val, root / "vqa" / "val_alt", vqa_stride, [last], progress, stats)
        if env_id in LAYOUTS and not distractors:
            write_scene_vqa(ep_train, root / "scenes" / "train", vqa_stride, progress=progress)
            write_scene_vqa(ep_val, root / "scenes" / "val", vqa_stride, progress=progress)
        summary["seconds"] = round(time.perf_counter() - t0, 1)
        summary["bytes"] = {
            str(p.relative_to(root)): sum(f.stat().st_size for f in p.glob("*.tar"))
            for p in sorted(root.glob("*/*"))
            if p.is_dir()
        }
        tmp = temp_path(root / "summary.json")  # written last: its presence says the build finished
        tmp.write_text(json.dumps(summary, indent=2))
        os.replace(tmp, root / "summary.json")
        return summary


def is_complete(out: str | os.PathLike, env_id: str) -> bool:
    """Whether ``build_task_data`` finished for ``env_id`` under ``out`` (its summary is written last) with
    the current demo camera."""
    root = Path(out) / env_id
    try:
        vqa = load_manifest(root / "vqa" / "val")
        episodes = load_manifest(root / "episodes" / "train")
    except (FileNotFoundError, ValueError):
        return False
    # Demos rendered from another camera are stale, and so are robot VQA shards without robot states:
    # rebuilding rewrites them (write_shards compares settings) and keeps what is still current.
    same_camera = episodes.get("camera") == camera_record(env_id)
    has_extra = (
        episodes.get("extra_layout") is not None
    )  # the image-mode extra (episodes' extra.npy), added later
    has_state = vqa.get("state_stats") is not None and has_extra
    from motvla.data.scenes import LAYOUTS

    # added later: older builds gain them (tasks with a scene layout only)
    has_scenes = env_id not in LAYOUTS or (root / "scenes" / "val" / "manifest.json").is_file()
    return same_camera and has_state and has_scenes and (root / "summary.json").is_file()


def build_default_data(
    out: str | os.PathLike = "data/default", workers: int = 2, progress: bool = True
) -> Path:
    """The embedded default data set, generated once and cached: procedural shapes VQA (general data) and
    motion-planned StackCube-v1 / PickCube-v1 demos with their robot VQA and robot-scene descriptions (about 14
    minutes on 2 cores)."""
    from functools import partial

    from motvla.data.procedural import procedural_sample
    from motvla.data.shards import worker_pool

    root = Path(out)
    for split, n in (("train", DEFAULT_SHAPES[0]), ("val", DEFAULT_SHAPES[1])):
        d = root / "shapes" / split
        if not (d / "manifest.json").is_file():
            write_shards(
                d,
                partial(procedural_sample, split=split, image_size=64),
                n,
                fmt=VQA_FORMAT,
                prefix=f"shapes-{split}",
                samples_per_shard=500,
                extra={"split": split, "image_size": 64},
                desc=f"shapes VQA ({split})",
                progress=progress,
            )
    todo = [(e, n) for e, n in DEFAULT_DEMOS.items() if not is_complete(root / "maniskill", e)]
    if todo:
        pool = worker_pool(workers) if workers > 1 else None
        try:
            for env_id, n in todo:
                build_task_data(root / "maniskill", env_id, n, workers=workers, pool=pool, progress=progress)
        finally:
            if pool is not None:
                pool.terminate()
    return root


DEFAULT_SHAPES = (4000, 400)
"""Train / val samples of the procedural shapes set in the embedded default."""
DEFAULT_DEMOS = {"PickCube-v1": 60, "StackCube-v1": 40}
"""Demos attempted per task in the embedded default (10% of them held out for validation)."""
