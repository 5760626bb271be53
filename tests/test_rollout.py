"""Closed-loop rollouts on real ManiSkill (CPU sim + render): metrics, seeds, and failures reported per episode."""

import numpy as np
import pytest
import torch

from helpers.serving import untrained_pickcube_policy
from motvla.sim.demos import EVAL_SEED_START
from motvla.sim.rollout import ScriptedSpec, eval_seeds, rollout

pytestmark = pytest.mark.sim


def test_rollout_of_a_real_policy_reports_per_episode_metrics():
    policy = untrained_pickcube_policy()
    res = rollout(policy, "PickCube-v1", eval_seeds(2), max_steps=12, video_episodes=1, progress=False)
    assert res["episodes"] == 2 and res["errors"] == 0
    assert [e["seed"] for e in res["per_episode"]] == [EVAL_SEED_START, EVAL_SEED_START + 1]
    assert all(e["steps"] == 12 for e in res["per_episode"])
    per = res["per_episode"]
    assert all(isinstance(e["success_once"], bool) and e["success_at_end"] <= e["success_once"] for e in per)
    assert res["success_once"] == sum(e["success_once"] for e in per) / 2
    assert res["success_once"] == 0.0  # 12 steps of an untrained policy do not bring the cube to the goal
    assert len(res["videos"]) == 1 and res["videos"][0].shape == (12, 64, 64, 3)
    assert res["env_steps"] == 24 and res["env_steps_per_s"] > 0
    with pytest.raises(ValueError, match="demonstration seeds"):
        eval_seeds(3, start=5)


class _Scripted:
    """A policy that outputs fixed actions (tests the loop's handling of what a policy may return)."""

    spec = ScriptedSpec(image_size=64, control_mode="pd_ee_delta_pos")
    reasoning = None
    choices = ()

    def __init__(self, action):
        self.action = np.asarray(action, np.float32)

    def reset(self, seed=None):
        pass

    def needs_image(self):
        return False

    def act(self, obs):
        return self.action


def test_out_of_range_and_non_finite_actions_are_reported_and_the_evaluation_goes_on():
    res = rollout(_Scripted([5.0, -5.0, 0.0, 1.0]), "PickCube-v1", eval_seeds(1), max_steps=5, progress=False)
    assert res["errors"] == 0 and res["clipped_steps"] == 5  # clipped into the action space, counted
    res = rollout(_Scripted([np.nan, 0, 0, 0]), "PickCube-v1", eval_seeds(2), max_steps=5, progress=False)
    assert res["episodes"] == 2 and res["errors"] == 2
    assert "non-finite action" in res["per_episode"][0]["error"] and res["success_once"] == 0


def test_a_crashed_env_or_failed_render_fails_one_episode_only():
    from motvla.sim.env import make_env

    made = []

    def flaky_make(*args, **kwargs):
        env = make_env(*args, **kwargs)
        made.append(env)
        if len(made) == 1:  # the first env crashes on its 3rd step
            orig, n = env.step, [0]

            def step(a):
                n[0] += 1
                if n[0] == 3:
                    raise RuntimeError("PhysX: simulated crash")
                return orig(a)

            env.step = step
        if len(made) == 2:  # the second cannot render

            def broken(*a, **k):
                raise RuntimeError("vk::Queue::submit: ErrorDeviceLost")

            env.unwrapped._get_obs_sensor_data = broken
        return env

    policy = untrained_pickcube_policy()
    res = rollout(policy, "PickCube-v1", eval_seeds(3), max_steps=6, progress=False, make=flaky_make)
    errs = [e["error"] for e in res["per_episode"]]
    assert "simulated crash" in errs[0]  # reported, env rebuilt
    assert errs[1] is not None and errs[1].startswith("render:") and "scripts/setup_sim_system.sh" in errs[1]
    assert errs[2] is None and res["per_episode"][2]["steps"] == 6  # the rest of the evaluation went on
    assert res["errors"] == 2


def test_policy_without_image_window_renders_only_to_reason():
    policy = untrained_pickcube_policy(use_images=False)
    policy.reset()
    assert not policy.needs_image()  # no reasoning (hde none) and no image window: never renders
    res = rollout(policy, "PickCube-v1", eval_seeds(1), max_steps=8, progress=False)
    assert res["errors"] == 0 and res["per_episode"][0]["steps"] == 8


def _failing_policy():
    raise FileNotFoundError("no stage-2 checkpoint at /nowhere")


def test_parallel_rollout_gives_the_episodes_of_one_process():
    """Two spawned workers, each with its own copy of the policy and its own simulator: the per-episode results and
    the recorded video are those of one process over the same seeds (every episode is seeded by its seed); a worker
    that cannot load the policy stops the evaluation with its error."""
    from motvla.sim.parallel import chunks, parallel_rollout

    seeds = eval_seeds(4)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the workers' setting below: the same float reductions
    try:
        one = rollout(
            untrained_pickcube_policy(), "PickCube-v1", seeds, max_steps=16, video_episodes=1, progress=False
        )
    finally:
        torch.set_num_threads(threads)
    two = parallel_rollout(untrained_pickcube_policy, "PickCube-v1", seeds, workers=2, threads=1,
                           max_steps=16, video_episodes=1, progress=False)  # fmt: skip
    assert len(chunks(seeds, 2)) == 4  # one episode per chunk here: both workers take several
    assert two["per_episode"] == one["per_episode"]
    assert {k: two[k] for k in ("episodes", "success_once", "success_at_end", "errors", "env_steps")} == {
        k: one[k] for k in ("episodes", "success_once", "success_at_end", "errors", "env_steps")
    }
    assert len(two["videos"]) == 1 and np.array_equal(two["videos"][0], one["videos"][0])
    with pytest.raises(FileNotFoundError, match="no stage-2 checkpoint"):
        parallel_rollout(_failing_policy, "PickCube-v1", seeds[:2], workers=2, threads=1, progress=False)


def test_the_rollout_callback_of_a_bf16_run_acts_in_bf16_on_the_runs_backbone(data, stage1, tmp_path):
    """A bf16-mixed stage-2 fit (online h^DE) with the rollout callback: the policy it builds at the end of the fit
    acts in bf16 on the training module's device, sharing the run's own backbone as that holds it (fp32 parameters
    under bf16-mixed: shared, not copied), and the rollout runs without an error (the bf16 expert takes the fp32
    backbone's h^DE). Before #35 it was built in fp32 on the CPU whatever the run's precision."""
    import yaml

    from helpers.stages import stage2_trainer, stage2_yaml
    from motvla.data.episodes import EpisodeDataModule
    from motvla.train.ae_dp import ActionExpertDP
    from motvla.train.callbacks.rollout import RolloutEvaluation

    c = yaml.safe_load(stage2_yaml(tmp_path, data, stage1, 1).read_text())
    module = ActionExpertDP(**{**c["model"]["init_args"], "num_inference_steps": 2})
    cb = RolloutEvaluation(
        num_episodes=1, max_steps=4, every_n_validations=0, video_episodes=0, progress=False
    )
    trainer = stage2_trainer(tmp_path, 1, precision="bf16-mixed", limit_val_batches=0, callbacks=[cb])
    trainer.fit(module, datamodule=EpisodeDataModule(**c["data"]["init_args"]))
    assert cb.last_policy == {"expert": "cpu torch.bfloat16", "backbone": "cpu torch.float32"}, cb.last_policy
    assert cb.history and cb.history[-1]["errors"] == 0, cb.history
    assert next(module.expert.parameters()).dtype == torch.float32  # the trained expert is left as it was
