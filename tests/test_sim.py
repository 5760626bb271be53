"""ManiSkill demonstrations with motion-step labels (marker ``sim``: needs ManiSkill + CPU rendering)."""

import os
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module", autouse=True)
def _maniskill():
    pytest.importorskip("mani_skill", reason="ManiSkill is an optional extra: pip install -e '.[sim]'")


# The first seed worth planning per task (measured 2026-12-22: PegInsertionSide-v1's seeds 0-5 fail to plan or to
# replay, or plan in 86 s where seed 6 takes 41 s; the others succeed at seed 0): what the demo test checks is a
# successful demo's contents, not how many seeds the planner needs
FIRST_SEED = {"PegInsertionSide-v1": 6}


def _first_demo(env_id, tries=8):
    from motvla.data.shards import Skip
    from motvla.sim.demos import demo_episode

    reasons = []
    for i in range(FIRST_SEED.get(env_id, 0), FIRST_SEED.get(env_id, 0) + tries):
        ep = demo_episode(i, env_id=env_id, seed_start=0, image_size=32)
        if not isinstance(ep, Skip):
            return ep
        reasons.append(ep.reason)
    pytest.fail(f"no successful {env_id} demo in {tries} seeds: {reasons}")


@pytest.mark.parametrize("env_id", ["PickCube-v1", "StackCube-v1", "PegInsertionSide-v1", "PullCubeTool-v1"])
def test_demo_has_contiguous_motion_segments_with_the_task_phrases(env_id):
    from motvla.sim.tasks import TASKS

    ep = _first_demo(env_id)
    spec = TASKS[env_id]
    T = len(ep.rgb)
    assert ep.rgb.shape == (T, 32, 32, 3) and ep.rgb.dtype == np.uint8 and ep.rgb.std() > 0
    # pd_ee_delta_pos: xyz + gripper; pd_ee_delta_pose: xyz + axis-angle + gripper
    assert ep.actions.shape == (T, 4 if spec.control_mode == "pd_ee_delta_pos" else 7)
    assert ep.control_mode == spec.control_mode
    assert ep.state.shape == (T, 25) and ep.privileged.shape[0] == T
    assert len(ep.step) == T  # every frame is labelled
    # contiguous, in order, all of them: 0, 0, ..., 1, 1, ..., K-1
    changes = np.flatnonzero(np.diff(ep.step)) + 1
    runs = np.split(ep.step, changes)
    assert [int(r[0]) for r in runs] == list(range(len(spec.steps)))
    assert ep.step_texts == list(spec.steps) and ep.task_prompts == list(spec.prompts)
    assert ep.success and ep.seed < 1_000_000


def test_hold_steps_end_a_demo_with_the_arm_still():
    """``hold_steps`` appends frames of zero motion (gripper kept) after the planner's last action, labelled with
    the last motion step; the arm comes to rest in them (ManiSkill's Panda is static below 0.2 rad/s on every arm
    joint, the two finger joints left out) and stay so."""
    from motvla.sim.demos import demo_episode, hold_action

    ep = _first_demo("PickCube-v1")
    i = ep.seed
    held = demo_episode(i, env_id="PickCube-v1", seed_start=0, image_size=32, hold_steps=25)
    T = len(ep.actions)
    assert len(held.actions) == T + 25 and len(held.step) == len(held.rgb) == T + 25
    # the demo itself is unchanged (a reused simulator replays a seed to ~1e-5, not bit for bit)
    np.testing.assert_allclose(held.actions[:T], ep.actions, atol=1e-4)
    np.testing.assert_allclose(held.state[:T], ep.state, atol=1e-3)
    assert (held.actions[T:, :3] == 0).all() and (held.actions[T:, 3] == ep.actions[-1, 3]).all()
    assert (held.step[T:] == ep.step[-1]).all()
    qvel = np.abs(held.state[:, 9:16]).max(
        -1
    )  # robot state: qpos (9), qvel (7 arm + 2 fingers), tcp pose (7)
    assert qvel[T + 5 :].max() < 0.2, qvel[T:]  # still from the sixth held frame on, to the last
    # an absolute controller holds by repeating its last command
    assert hold_action("pd_joint_pos", np.arange(8.0)).tolist() == list(range(8))
    assert hold_action("pd_ee_delta_pose", np.ones(7)).tolist() == [0, 0, 0, 0, 0, 0, 1]


def test_demo_camera_is_the_tasks_and_recorded():
    from motvla.sim.env import camera_record, make_env
    from motvla.sim.tasks import TASKS

    spec = TASKS["PickCube-v1"]
    assert spec.camera is not None and TASKS["PegInsertionSide-v1"].camera is None
    env = make_env("PickCube-v1", obs_mode="rgb", image_size=32)
    try:
        cfg = env.unwrapped._sensor_configs["base_camera"]
        assert cfg.width == cfg.height == 32 and cfg.fov == pytest.approx(spec.camera.fov)
        assert np.allclose(
            cfg.pose.raw_pose[0].numpy()[:3] if hasattr(cfg.pose, "raw_pose") else cfg.pose.p, spec.camera.eye
        )
    finally:
        env.close()
    assert camera_record("PickCube-v1") == {
        "eye": list(spec.camera.eye),
        "target": list(spec.camera.target),
        "fov": spec.camera.fov,
    }
    assert camera_record("PegInsertionSide-v1") is None


def test_both_shard_kinds_load_through_the_datamodules(tmp_path):
    from motvla.data import EpisodeDataModule, Source, VQADataModule
    from motvla.sim.dataset import build_task_data

    summary = build_task_data(
        tmp_path, "PickCube-v1", 3, val_episodes=1, image_size=32, workers=1, progress=False
    )
    assert summary["train"]["kept"] >= 1 and summary["val"]["kept"] == 1
    root = tmp_path / "PickCube-v1"
    ep = EpisodeDataModule(
        train=str(root / "episodes" / "train"),
        batch_size=8,
        num_workers=0,
        resample=False,
        samples_per_epoch=None,
    )
    ep.setup()
    b = next(iter(ep.train_dataloader()))
    assert b["rgb"].shape[1:] == (5, 32, 32, 3) and b["actions"].shape[1:] == (16, 4)
    from motvla.sim.tasks import TASKS

    assert set(b["step_text"]) <= set(TASKS["PickCube-v1"].steps)
    vqa = VQADataModule(
        train=[Source(str(root / "vqa" / "train"))],
        val=[Source(str(root / "vqa" / "val_alt"))],
        batch_size=4,
        num_workers=0,
        resample=False,
        samples_per_epoch=None,
        shuffle_buffer=0,
        state_dim=25,
    )
    vqa.setup()
    b = next(iter(vqa.train_dataloader()))
    assert all(p.startswith("Your meta task is: ") for p in b["prompt"])
    # every robot sample carries its frame's robot state; the manifests carry the training episodes' range
    from motvla.data import load_manifest
    from motvla.data.shards import read_episodes

    states = {
        f"{e.key}-t{t:04d}": e.state[t]
        for e in read_episodes(root / "episodes" / "train", False)
        for t in range(len(e.state))
    }
    assert b["has_state"].all() and b["state"].shape == (4, 25)
    for k, row in zip(b["key"], b["state"], strict=True):
        assert np.array_equal(row.numpy(), states[k])
    ep_stats = load_manifest(root / "episodes" / "train")["stats"]["state"]
    assert vqa.state_stats() == {"min": ep_stats["min"], "max": ep_stats["max"]}
    assert load_manifest(root / "vqa" / "val")["state_stats"] == ep_stats
    assert b["is_fast"].all() and b["pixel_values"].shape[1:] == (3, 32, 32)
    alt = next(iter(vqa.val_dataloader()))
    # the held-out paraphrase is only in val_alt
    from motvla.sim.tasks import TASKS

    held_out = TASKS["PickCube-v1"].prompts[-1]
    assert all(held_out in p for p in alt["prompt"]) and not any(held_out in p for p in b["prompt"])


def test_missing_renderer_gives_the_doctor_message():
    env = dict(os.environ, VK_ICD_FILENAMES="/nonexistent/icd.json")
    code = (
        "from motvla.sim.env import make_env, SimulatorUnavailable\n"
        "try:\n"
        "    e = make_env('PickCube-v1', obs_mode='rgb', image_size=32); e.reset(seed=0)\n"
        "except SimulatorUnavailable as err:\n"
        "    print('MSG', err)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert "MSG ManiSkill cannot render on this machine" in r.stdout, r.stdout + r.stderr
    assert "scripts/setup_sim_system.sh" in r.stdout
    d = subprocess.run(
        [sys.executable, "-m", "motvla.cli", "doctor"], env=env, capture_output=True, text=True, timeout=120
    )
    assert d.returncode == 1 and "[FAIL] CPU rendering" in d.stdout and "setup_sim_system.sh" in d.stdout
