"""motvla's own ManiSkill scenes: distractors and the language-steered PickCubeChoice-v1 (marker ``sim``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytestmark = pytest.mark.sim

pytest.importorskip("mani_skill")


def _xy(actor):
    return actor.pose.p[0, :2].cpu().numpy()


def test_distractors_keep_the_task_layout_and_clear_every_task_object():
    from motvla.sim.env import make_env
    from motvla.sim.envs import CLEARANCE, DISTRACTOR_HALF_SIZE

    plain = make_env("PickCube-v1", obs_mode="state")
    busy = make_env("PickCube-v1", obs_mode="state", distractors=3)
    try:
        for seed in (0, 7, 1_000_003):
            o1, _ = plain.reset(seed=seed)
            o2, _ = busy.reset(seed=seed)
            # same task layout for a seed, and the distractors are not in the privileged state
            np.testing.assert_array_equal(o1.cpu().numpy(), o2.cpu().numpy())
            u = busy.unwrapped
            assert [a.name for a in u.distractors] == [
                "distractor-blue",
                "distractor-yellow",
                "distractor-purple",
            ]
            others = [_xy(u.cube), _xy(u.goal_site)]
            for a in u.distractors:
                p = a.pose.p[0].cpu().numpy()
                assert p[2] == pytest.approx(DISTRACTOR_HALF_SIZE)  # on the table
                for q in others:
                    assert np.linalg.norm(p[:2] - q) >= CLEARANCE - 1e-6
                others.append(p[:2])
    finally:
        plain.close()
        busy.close()


def test_distractor_count_is_checked():
    from motvla.sim.env import make_env

    with pytest.raises(ValueError, match="between 0 and 5"):
        make_env("PickCube-v1", obs_mode="state", distractors=6)


def test_distractor_demos_record_the_scene_and_the_rollout_builds_it(tmp_path):
    from motvla.sim.dataset import build_task_data
    from motvla.sim.rollout import rollout

    summary = build_task_data(tmp_path, "PickCube-v1", 2, val_episodes=1, image_size=32, workers=1, distractors=2,
                              progress=False)  # fmt: skip
    root = tmp_path / "PickCube-2Distractors-v1"
    manifest = json.loads((root / "episodes" / "train" / "manifest.json").read_text())
    assert manifest["env_id"] == "PickCube-v1"
    assert manifest["scene"]["distractors"] == 2
    assert manifest["scene"]["colours"] == ["blue", "yellow"]
    assert summary["train"]["attempted"] == 1
    assert not (root / "scenes").exists()  # the scene descriptions know no distractors
    # the image-mode extra (PickCube's goal, hidden from the camera) is recorded, and equals the privileged goal
    assert manifest["extra_layout"] == {"keys": ["is_grasped", "tcp_pose", "goal_pos"], "dims": [1, 7, 3]}
    assert "extra" in manifest["stats"]
    from motvla.data.shards import read_episodes

    for ep in read_episodes(root / "episodes" / "train"):
        assert ep.extra.shape == (len(ep.state), 11)
        np.testing.assert_allclose(ep.extra[:, 8:11], ep.privileged[:, 26:29])  # PickCube's goal_pos in both

    made = []

    def make(env_id, **kw):
        from motvla.sim.env import make_env

        made.append(kw.get("distractors", 0))
        return make_env(env_id, **kw)

    from motvla.sim.rollout import ScriptedSpec

    class Still:
        spec = ScriptedSpec(scene=manifest["scene"])
        reasoning, choices = None, ()

        def reset(self, seed=None):
            pass

        def needs_image(self):
            return False

        def act(self, obs):
            return np.zeros(4, np.float32)

    res = rollout(Still(), "PickCube-v1", [1_000_000], max_steps=2, make=make, progress=False)
    assert made == [2] and res["episodes"] == 1 and res["errors"] == 0

    class ReadsStackCubesExtra(Still):
        spec = ScriptedSpec(scene=manifest["scene"], extra_layout={"keys": ["tcp_pose"], "dims": [7]})

    with pytest.raises(ValueError, match="image-mode extra laid out as"):
        rollout(ReadsStackCubesExtra(), "PickCube-v1", [1_000_000], max_steps=2, progress=False)


def test_choice_success_is_the_named_cube_and_the_state_hides_the_target():
    import torch
    from mani_skill.utils.structs.pose import Pose

    from motvla.sim.env import make_env
    from motvla.sim.envs import CHOICE_CLEARANCE

    env = make_env("PickCubeChoice-v1", obs_mode="state")
    try:
        drawn = set()
        for seed in range(12):
            env.reset(seed=seed)
            u = env.unwrapped
            drawn.add(u.target)
            assert np.linalg.norm(_xy(u.cubes["red"]) - _xy(u.cubes["blue"])) >= CHOICE_CLEARANCE - 1e-6
        assert drawn == {"red", "blue"}  # the seed draws either

        o_red, _ = env.reset(seed=3, options={"target": "red"})
        o_blue, _ = env.reset(seed=3, options={"target": "blue"})
        np.testing.assert_array_equal(o_red.cpu().numpy(), o_blue.cpu().numpy())  # nothing of the target
        # ... also once a cube is held: the same actions give the same states whichever cube the prompt names
        grasp = np.array(
            [[0, 0, -0.5, 1.0]] * 10 + [[0, 0, 0, -1.0]] * 10 + [[0, 0, 0.3, -1.0]] * 5, np.float32
        )
        states = {}
        for t in ("red", "blue"):
            env.reset(seed=3, options={"target": t})
            states[t] = [env.step(a)[0].cpu().numpy() for a in grasp]
        np.testing.assert_array_equal(np.stack(states["red"]), np.stack(states["blue"]))

        u = env.unwrapped
        assert u.target == "blue" and u.cube is u.cubes["blue"]
        goal = u.goal_site.pose.p
        u.cubes["red"].set_pose(Pose.create_from_pq(goal, torch.tensor([[1.0, 0, 0, 0]])))
        info = u.evaluate()
        assert bool(info["red_placed"]) and not bool(info["blue_placed"])
        assert not bool(info["success"])  # the red cube at the goal, but the prompt named blue
        u.cubes["blue"].set_pose(Pose.create_from_pq(goal, torch.tensor([[1.0, 0, 0, 0]])))
        info = u.evaluate()
        assert bool(info["blue_placed"]) and bool(info["is_obj_placed"])

        # the target token's layout (TaskSpec.target_state_split, after the 25-wide robot state): each cube's part
        # starts with its pose, in the order of the targets
        from motvla.sim.tasks import task

        spec = task("PickCubeChoice-v1")
        priv = env.reset(seed=5)[0][0].cpu().numpy()
        assert priv.shape == (sum(spec.target_state_split[1:]),)
        assert set(spec.target_slots) == set(spec.targets)
        for name, sl in spec.target_slots.items():
            np.testing.assert_allclose(priv[sl][:7], u.cubes[name].pose.raw_pose[0].cpu().numpy(), atol=1e-6)

        with pytest.raises(ValueError, match="target must be one of"):
            env.reset(seed=0, options={"target": "green"})
    finally:
        env.close()


def test_choice_demo_names_its_target_and_takes_that_cube_to_the_goal():
    from motvla.sim.demos import demo_episode
    from motvla.sim.env import make_env

    env = make_env("PickCubeChoice-v1", obs_mode="state")
    env.reset(seed=0)
    target = env.unwrapped.target
    env.close()
    ep = demo_episode(0, env_id="PickCubeChoice-v1", seed_start=0, image_size=32)
    assert ep.task_prompts[0] == f"Pick up the {target} cube and move it to the green goal."
    assert ep.step_texts[0] == f"Move toward the {target} cube."
    assert all(target in p for p in ep.task_prompts)
    # the privileged state (PickCubeChoiceEnv._get_obs_extra after the robot's 18): is_grasped, tcp pose (7),
    # goal (3), then per cube (red, blue) its pose (7), tcp -> cube (3), cube -> goal (3)
    last = ep.privileged[-1]
    goal = last[26:29]
    pos = {"red": last[29:32], "blue": last[42:45]}
    np.testing.assert_allclose(goal - pos["red"], last[39:42], atol=1e-5)  # the layout is as read
    assert np.linalg.norm(pos[target] - goal) < 0.04  # the last recorded frame is one step before the end
    other = "blue" if target == "red" else "red"
    assert np.linalg.norm(pos[other] - goal) > 0.025


def test_steered_rollout_names_the_target_and_scores_the_named_cube():
    from motvla.sim.rollout import ScriptedSpec, format_results, rollout

    prompts = []

    class Still:
        spec, reasoning, choices = ScriptedSpec(), None, ()

        def reset(self, task_prompt=None, seed=None):
            prompts.append(task_prompt)

        def needs_image(self):
            return False

        def act(self, obs):
            return np.zeros(4, np.float32)

    seeds = [1_000_000, 1_000_001]
    res = rollout(Still(), "PickCubeChoice-v1", seeds, max_steps=2, target="blue", progress=False)
    assert prompts == ["Pick up the blue cube and move it to the green goal."] * 2
    assert [e["target"] for e in res["per_episode"]] == ["blue", "blue"]
    assert res["steering"]["blue"]["episodes"] == 2 and res["steering"]["blue"]["follows"] is None
    assert "prompt names blue" in format_results([res])
    with pytest.raises(ValueError, match="no target 'green'"):
        rollout(Still(), "PickCubeChoice-v1", seeds, target="green", progress=False)

    class Chooser(Still):  # a target-token policy's record: each plan's weights on the candidates
        def reset(self, task_prompt=None, seed=None):
            self.choices, self.w = [], 0.6 if seed == seeds[0] else 0.9

        def act(self, obs):
            self.choices.append(np.array([1 - self.w, self.w]))
            self.w = 1.0
            return np.zeros(4, np.float32)

    res = rollout(Chooser(), "PickCubeChoice-v1", seeds, max_steps=2, target="blue", progress=False)
    # the episode's mean over its plans: (0.6 + 1.0) / 2 and (0.9 + 1.0) / 2 on blue; the prompt's mean over both
    assert [e["choice"] for e in res["per_episode"]] == [[0.2, 0.8], [0.05, 0.95]]
    assert res["steering"]["blue"]["choice"] == [0.125, 0.875]
    assert "weights on the candidates [0.125, 0.875]" in format_results([res])
    assert (
        "choice"
        not in rollout(Still(), "PickCubeChoice-v1", seeds[:1], max_steps=1, target="red", progress=False)[
            "steering"
        ]["red"]
    )
