"""Robot-scene descriptions (stage 0's general data): facts read from the privileged state, answers that are never
motion steps, the layouts against a live ManiSkill environment."""

import numpy as np
import pytest

from helpers.episodes import privileged_state, scene_episode
from motvla.data import Source, VQADataModule
from motvla.data.robot_vqa import write_robot_vqa, write_scene_vqa
from motvla.data.scenes import (
    LAYOUTS,
    SCENE_FIELDS,
    Scene,
    episode_scene_samples,
    relation,
    scene_questions,
    scene_vector,
)
from motvla.data.shards import load_manifest, write_shards
from motvla.model.prompting import META_TEMPLATE
from motvla.sim.tasks import TASKS


def test_facts_come_from_the_privileged_state():
    # PickCube: the cube on the table below an open gripper
    sc = Scene.from_state(
        "PickCube-v1", privileged_state("PickCube-v1", (0, 0, 0.2), {"red cube": (0, 0, 0.02)})
    )
    assert sc.gripper == "open" and sc.support("red cube") == "table"
    answers = {k: a for k, _, a, _ in scene_questions(sc)}
    assert answers["to_gripper/red cube"] == "It is below the gripper."
    assert answers["colour"] == "It is red." and answers["count"] == "One."
    # PickCube's own is_grasped flag, the cube lifted with it
    sc = Scene.from_state(
        "PickCube-v1",
        privileged_state("PickCube-v1", (0, 0, 0.1), {"red cube": (0, 0, 0.1)}, gap=0.04, grasped=1.0),
    )
    answers = {k: a for k, _, a, _ in scene_questions(sc)}
    assert answers["gripper"] == "The gripper is holding the red cube."
    assert answers["support/red cube"] == "It is lifted above the table."
    assert answers["to_gripper/red cube"] == "It is in the gripper."
    # StackCube (no is_grasped flag): fingers closed on the red cube, which sits on the green one
    stack = {"red cube": (0.1, 0.0, 0.06), "green cube": (0.1, 0.0, 0.02)}
    sc = Scene.from_state("StackCube-v1", privileged_state("StackCube-v1", (0.1, 0.0, 0.06), stack, gap=0.04))
    answers = {k: a for k, _, a, _ in scene_questions(sc)}
    assert sc.gripper == "holding" and answers["support/red cube"] == "It is on the green cube."
    assert answers["to_object/red cube"] == "It is on top of the green cube."
    assert answers["objects"] == "A red cube and a green cube." and answers["count"] == "Two."
    # closed on nothing
    apart = {"red cube": (0.1, 0.1, 0.02), "green cube": (0.1, -0.1, 0.02)}
    sc = Scene.from_state("StackCube-v1", privileged_state("StackCube-v1", (0.1, 0.1, 0.2), apart, gap=0.0))
    assert sc.gripper == "closed"
    answers = {k: a for k, _, a, _ in scene_questions(sc)}
    assert answers["to_object/red cube"] == "It is to the left of the green cube."  # +y is the robot's left


def test_scene_vector_is_the_privileged_state_in_decimetres():
    f = {name: i for i, name in enumerate(SCENE_FIELDS)}
    sc = Scene.from_state(
        "PickCube-v1",
        privileged_state(
            "PickCube-v1", (0.05, 0.0, 0.1), {"red cube": (0.0, 0.02, 0.1)}, gap=0.04, grasped=1.0
        ),
    )
    v = scene_vector(sc)
    assert v.shape == (len(SCENE_FIELDS),) and v.dtype == np.float32
    np.testing.assert_allclose(
        v[[f["red cube - gripper x"], f["red cube - gripper y"]]], [-0.5, 0.2], atol=1e-6
    )
    assert v[f["finger gap"]] == pytest.approx(0.4) and v[f["red cube height"]] == pytest.approx(0.8)
    assert v[f["holding"]] == 1.0
    green = [i for n, i in f.items() if n.startswith("green cube")]
    assert np.isnan(v[green]).all() and np.isfinite(np.delete(v, green)).all()  # PickCube has no green cube
    apart = {"red cube": (0.1, 0.1, 0.02), "green cube": (0.1, -0.1, 0.02)}
    v = scene_vector(
        Scene.from_state("StackCube-v1", privileged_state("StackCube-v1", (0.1, 0.1, 0.2), apart, gap=0.0))
    )
    assert np.isfinite(v).all() and v[f["green cube - gripper y"]] == pytest.approx(-2.0)
    assert v[f["holding"]] == 0.0 and v[f["green cube height"]] == pytest.approx(0.0, abs=1e-6)


def test_relations_name_the_largest_difference_and_are_at_within_the_margin():
    assert relation(np.array([0.1, 0.0, 0.0]), np.zeros(3)) == "in front of"
    assert relation(np.array([0.0, -0.1, 0.05]), np.zeros(3)) == "to the right of"
    assert relation(np.array([0.0, 0.0, -0.04]), np.zeros(3)) == "below"
    assert relation(np.array([0.02, -0.02, 0.01]), np.zeros(3)) is None


def test_a_state_of_another_width_is_refused():
    with pytest.raises(ValueError, match="42 values"):
        Scene.from_state("PickCube-v1", np.zeros(48, np.float32))
    with pytest.raises(ValueError, match="no privileged-state layout"):
        Scene.from_state("PegInsertionSide-v1", np.zeros(48, np.float32))


def test_samples_regenerate_bit_for_bit_and_vary_their_phrasing():
    ep = scene_episode("StackCube-v1", 3, T=40)
    a, b = list(episode_scene_samples(ep, 2)), list(episode_scene_samples(ep, 2))
    assert [(s.key, s.prompt, s.answer) for s in a] == [(s.key, s.prompt, s.answer) for s in b]
    assert len(a) == 2 * 20 and len({s.key for s in a}) == len(a)
    assert len({s.prompt for s in a}) > 8  # several kinds, several phrasings each
    assert {s.mode for s in a} <= {"fast", "slow"}


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    """An episode set of both tasks, its robot VQA (motion steps) and its scene descriptions, as the data commands
    write them."""
    root = tmp_path_factory.mktemp("scenes")
    eps = [scene_episode(e, s) for e in ("PickCube-v1", "StackCube-v1") for s in range(3)]
    write_shards(root / "episodes", lambda i: eps[i], len(eps), fmt="motvla.episode", samples_per_shard=4,
                 progress=False)  # fmt: skip
    write_robot_vqa(root / "episodes", root / "vqa", 2, [0], progress=False)
    write_scene_vqa(root / "episodes", root / "scenes", 2, progress=False)
    return root


def test_stage0_data_never_holds_a_motion_step_label(sets):
    """Every answer stage 0 reads from the scene set (through the data module, as it trains) is checked against every
    motion step of every task; the robot VQA of the same frames is what stage 0 refuses."""
    steps = {t for spec in TASKS.values() for t in spec.steps}
    dm = VQADataModule(train=[Source(str(sets / "scenes"))], val=[Source(str(sets / "scenes"))], num_workers=0,
                       answer_mode="slow", batch_size=8, samples_per_epoch=None, resample=False)  # fmt: skip
    assert dm.motion_step_sources() == []
    dm_robot = VQADataModule(train=[Source(str(sets / "vqa"))], num_workers=0)
    assert dm_robot.motion_step_sources() == [str(sets / "vqa")]
    dm.setup("fit")
    seen = 0
    for batch in dm.train_dataloader():
        for prompt, answer in zip(batch["prompt"], batch["answer"], strict=True):
            assert answer not in steps and not any(s in answer for s in steps), answer
            assert "meta task" not in prompt.lower() and META_TEMPLATE.split("{")[0] not in prompt
            seen += 1
    assert seen == load_manifest(sets / "scenes")["num_samples"] == 6 * 6 * 2
    assert "episodes" not in load_manifest(sets / "scenes")  # the marker of motion-step sets


def test_scene_shards_carry_the_scene_vector_into_the_batches(sets):
    """Each written scene sample carries its frame's scene vector (stage 0's auxiliary target), and the batches
    stack it: NaN where a quantity does not apply."""
    from motvla.data.shards import read_vqa

    samples = list(read_vqa(sets / "scenes"))
    assert all(s.scene is not None and s.scene.shape == (len(SCENE_FIELDS),) for s in samples)
    pick = next(s for s in samples if s.key.startswith("scene-PickCube"))
    assert np.isnan(pick.scene[SCENE_FIELDS.index("green cube x")])
    dm = VQADataModule(train=[Source(str(sets / "scenes"))], num_workers=0, answer_mode="slow", batch_size=8,
                       samples_per_epoch=None, resample=False)  # fmt: skip
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    scene = np.asarray(batch["scene"])
    assert scene.shape == (8, len(SCENE_FIELDS)) and np.isfinite(scene[:, 0]).all()


def test_fast_answers_fit_the_queries(sets, tokenizer):
    from motvla.data.shards import read_vqa

    samples = list(read_vqa(sets / "scenes"))
    longest = max(len(tokenizer(s.answer)["input_ids"]) + 1 for s in samples if s.mode == "fast")
    assert longest <= 16  # the debug preset's queries decode them in one pass (with EOS)


@pytest.mark.sim
@pytest.mark.parametrize("env_id", sorted(LAYOUTS))
def test_layouts_are_maniskills_state_observation(env_id):
    """The slices of :data:`LAYOUTS` read the live environment's own poses out of its flattened state observation."""
    pytest.importorskip("mani_skill", reason="ManiSkill is an optional extra: pip install -e '.[sim]'")
    from motvla.sim.env import make_env

    env = make_env(env_id, obs_mode="state")
    try:
        obs, _ = env.reset(seed=5)
        for _ in range(3):
            obs, *_ = env.step(env.action_space.sample())
        p = obs[0].cpu().numpy() if obs.ndim == 2 else obs.cpu().numpy()
        lay, u = LAYOUTS[env_id], env.unwrapped
        assert p.shape == (lay.width,)
        np.testing.assert_allclose(p[lay.qpos], u.agent.robot.get_qpos()[0].numpy(), atol=1e-5)
        np.testing.assert_allclose(p[lay.tcp_pose], u.agent.tcp.pose.raw_pose[0].numpy(), atol=1e-5)
        actors = (
            {"red cube": u.cube} if env_id == "PickCube-v1" else {"red cube": u.cubeA, "green cube": u.cubeB}
        )
        for name, actor in actors.items():
            np.testing.assert_allclose(p[lay.objects[name]], actor.pose.raw_pose[0].numpy(), atol=1e-5)
        if lay.is_grasped is not None:
            assert p[lay.is_grasped] == float(u.agent.is_grasping(u.cube)[0])
    finally:
        env.close()


def test_a_bad_scene_vector_is_refused_naming_it():
    from motvla.data.formats import BadSample, VQASample

    img = [np.zeros((8, 8, 3), np.uint8)]
    for bad, why in ((np.full(3, np.nan, np.float32), "nothing but NaN"), (np.array([1.0, np.inf]), "inf"),
                     (np.zeros((2, 2), np.float32), "1-D float")):  # fmt: skip
        with pytest.raises(BadSample, match=why):
            VQASample(key="k", prompt="p", answer="a", source="s", mode="fast", images=img, scene=bad)
    s = VQASample(key="k", prompt="p", answer="a", source="s", mode="fast", images=img,
                  scene=np.array([0.5, np.nan], np.float32))  # fmt: skip
    back = VQASample.from_wds(s.to_wds())
    np.testing.assert_array_equal(
        back.scene, s.scene
    )  # NaN marks a quantity that does not apply, kept as NaN
