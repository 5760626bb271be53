"""Stage 2 over a mixture of tasks (#36 item 1): one action expert trained on several episode shard sets with
sampling weights, each task scaled by its own statistics (or one joint set), tasks of narrower state or action
spaces padded to the widest with the padded action dimensions out of the loss, and the held-out loss reported per
task."""

import numpy as np
import pytest
import torch

from helpers.episodes import write_stack_cube_episodes
from helpers.stages import TINY_EXPERT, stage2_datamodule
from motvla.core.errors import ConfigError
from motvla.data.pipeline import Source


@pytest.fixture(scope="module")
def two_tasks(tmp_path_factory):
    """Task A: StackCube-like, robot state 7, actions 4 (the frame index); task B: robot state 5, actions 3 (the
    frame index plus 100, so the two tasks' statistics differ), recorded as PickCube-v1."""
    d = tmp_path_factory.mktemp("two_tasks")
    write_stack_cube_episodes(d / "a", n=6)
    write_stack_cube_episodes(d / "b", n=4, ds=5, da=3)
    import json

    for task, env, shift in (
        ("a", "StackCube-v1", 0),
        ("b", "PickCube-v1", 100),
    ):  # as the demo writer records
        m = json.loads((d / task / "manifest.json").read_text())
        m["env_id"] = env
        s = m["stats"]["actions"]
        s["min"], s["max"] = [v + shift for v in s["min"]], [v + shift for v in s["max"]]
        (d / task / "manifest.json").write_text(json.dumps(m))
    return d


def _mixture(d, weights=(3.0, 1.0), **kw):
    return stage2_datamodule([Source(str(d / "a"), weights[0]), Source(str(d / "b"), weights[1])], **kw)


def test_a_mixture_samples_its_tasks_by_weight_and_pads_the_narrower_one(two_tasks):
    """Weights 3:1 over 800 windows: task A's share within 0.06 of 0.75 (about 4 binomial standard deviations at
    n = 800). Task B's windows are padded to A's widths (state 7, actions 4) with zeros, its own action dimensions
    marked in ``action_dims``, and scaled by its own statistics (its actions read back through them as B's)."""
    dm = _mixture(two_tasks, samples_per_epoch=800, batch_size=16)
    dm.setup()
    assert [t.name for t in dm.tasks] == ["StackCube-v1", "PickCube-v1"]
    assert (dm.state_dim, dm.action_dim) == (7, 4)
    tasks, seen = [], {}
    for b in dm.train_dataloader():
        tasks += b["task"].tolist()
        for i in (0, 1):
            sel = b["task"] == i
            if sel.any() and i not in seen:
                seen[i] = {k: v[sel] for k, v in b.items() if torch.is_tensor(v)}
    assert len(tasks) == 800 and abs(tasks.count(0) / 800 - 0.75) < 0.06
    a, b = seen[0], seen[1]
    assert a["action_dims"].all() and b["action_dims"][:, :3].all() and not b["action_dims"][:, 3].any()
    assert (b["state"][..., 5:] == 0).all() and (b["actions"][..., 3] == 0).all()
    assert b["state"][..., :5].abs().max() > 0  # the real part is the episode's
    # B's actions are its frame index + 0 in the files, scaled by B's statistics (shifted by 100): read back
    # through B's normaliser they are the index + 0, through A's they would be 100 lower
    raw = dm.tasks[1].action_norm.unnormalize(b["actions"][0, :, :3].numpy())
    assert np.all(raw >= 0) and np.all(raw < 20), raw


def test_joint_statistics_need_equal_widths_and_span_every_task(two_tasks, tmp_path):
    with pytest.raises(ConfigError, match=r"normalization: joint .* per_task"):
        _mixture(two_tasks, normalization="joint").setup()
    write_stack_cube_episodes(tmp_path / "c", n=4)  # A's widths
    dm = stage2_datamodule([str(two_tasks / "a"), {"shards": str(tmp_path / "c"), "name": "c"}],
                           normalization="joint")  # fmt: skip
    dm.setup()
    lo = np.minimum(
        dm.tasks[0].manifest["stats"]["actions"]["min"], dm.tasks[1].manifest["stats"]["actions"]["min"]
    )
    assert dm.tasks[0].stats is dm.tasks[1].stats and np.allclose(dm.tasks[0].stats["actions"]["min"], lo)


def test_tasks_need_their_own_names_and_a_held_out_set_each(two_tasks):
    with pytest.raises(ConfigError, match="each needs its own name"):
        stage2_datamodule([str(two_tasks / "a"), str(two_tasks / "a")]).setup()
    with pytest.raises(ConfigError, match=r"1 shard set.* 2 task"):
        stage2_datamodule([str(two_tasks / "a"), str(two_tasks / "b")], str(two_tasks / "a")).setup()


def test_the_masked_loss_is_the_task_loss_over_its_own_dimensions(two_tasks):
    """The denoising loss of a batch of task B (3 action dimensions, padded to 4) is the mean squared error over
    B's 3 dimensions and real actions alone, computed here from the same noise and prediction; a batch of the
    widest task counts all 4, as a single-task run always did."""
    from motvla.model.action_config import ActionExpertConfig
    from motvla.model.action_expert import ActionExpert
    from motvla.train.ae_dp import ActionExpertDP

    dm = _mixture(two_tasks, use_rgb=False)
    dm.setup()
    module = ActionExpertDP(hde="none", expert=TINY_EXPERT, total_steps=2)
    module.expert = ActionExpert(ActionExpertConfig.from_dict({**TINY_EXPERT, "action_dim": 4, "state_dim": 7,
                                 "action_horizon": 4, "obs_horizon": 2, "use_images": False}))  # fmt: skip
    batches = {0: [], 1: []}
    for b in dm.train_dataloader():
        for i in (0, 1):
            sel = b["task"] == i
            batches[i].append({k: (v[sel] if torch.is_tensor(v) else [x for x, s in zip(v, sel, strict=True) if s])
                               for k, v in b.items()})  # fmt: skip
    for i, dims in ((1, 3), (0, 4)):
        batch = {k: (torch.cat([p[k] for p in batches[i]]) if torch.is_tensor(batches[i][0][k])
                     else [x for p in batches[i] for x in p[k]]) for k in batches[i][0]}  # fmt: skip
        got, _ = module._loss(batch, torch.Generator().manual_seed(0))
        g = torch.Generator().manual_seed(0)  # the same draws as the loss's
        actions = batch["actions"].float()
        noise = torch.randn(actions.shape, generator=g)
        k = torch.randint(0, module.noise_scheduler.config.num_train_timesteps, (len(actions),), generator=g)
        with torch.no_grad():
            pred = module.expert(
                module.noise_scheduler.add_noise(actions, noise, k), k, **module.observation(batch)
            )
        err = (pred - noise)[..., :dims] ** 2
        want = err[batch["action_mask"]].mean()
        torch.testing.assert_close(got.detach(), want, rtol=1e-5, atol=1e-7)


PROMPTS = {"near": "Reach the near cube.", "far": "Reach the far cube."}
WIDTH = {
    "near": 2,
    "far": 1,
}  # state and action dimensions: "far" is the narrower task, padded in the mixture
OFFSET = {"near": 0.0, "far": 10.0}


@pytest.fixture(scope="module")
def near_far(tmp_path_factory):
    """Two tasks of the same observations (states ramping over the episode) whose actions are the same ramp in
    their own units: "near" 2-D from 0 to 1, "far" 1-D from 10 to 11 (its state 1-D too). Scaled by each task's own
    statistics (the default, ``per_task``) the expert's targets are the same for both in the dimensions they share;
    only the task's statistics and width, which the policy picks by the prompt, tell them apart. One action expert
    trained on both for 200 steps; returns (its ``motvla`` checkpoint section, the ramp)."""
    import json

    from helpers.stages import stage2_trainer
    from motvla.data import Episode, compute_episode_stats, write_shards
    from motvla.data.formats import EPISODE_FORMAT
    from motvla.train.ae_dp import ActionExpertDP

    d = tmp_path_factory.mktemp("near_far")
    T = 8
    ramp = np.linspace(0, 1, T, dtype=np.float32)[:, None].repeat(2, 1)
    for name in ("near", "far"):
        w = WIDTH[name]
        eps = [Episode(key=f"{name}-{i}", rgb=np.zeros((T, 8, 8, 3), np.uint8), state=ramp[:, :w].copy(),
                       actions=ramp[:, :w] + OFFSET[name], step=np.zeros(T, np.int64), step_texts=["Move."],
                       task_prompts=[PROMPTS[name]], env_id=f"{name}-v1", control_mode="pd_ee_delta_pos", seed=i,
                       success=True)
               for i in range(2)]  # fmt: skip
        write_shards(d / name, lambda i, eps=eps: eps[i], 2, fmt=EPISODE_FORMAT, progress=False)
        compute_episode_stats(d / name, progress=False)
        m = json.loads((d / name / "manifest.json").read_text())
        m.update(env_id=f"{name}-v1", prompts=[PROMPTS[name]])  # as the demo writer records them
        (d / name / "manifest.json").write_text(json.dumps(m))
    dm = stage2_datamodule([str(d / "near"), str(d / "far")], use_rgb=False, batch_size=16,
                           samples_per_epoch=16 * 20)  # fmt: skip
    module = ActionExpertDP(hde="none", backbone_ckpt=None, use_ema=False, lr=3e-3, warmup_steps=1,
                            total_steps=200, expert={**TINY_EXPERT, "use_images": False})  # fmt: skip
    stage2_trainer(d / "run", 200, limit_val_batches=0).fit(module, datamodule=dm)
    return {**module.meta, "ema_state_dict": module.ema_weights()}, ramp


def _error(chunk, ramp, name):
    return float(np.abs(chunk - (ramp[:4, : WIDTH[name]] + OFFSET[name])).mean())


def test_a_multitask_policy_acts_in_the_units_of_the_task_its_prompt_names(near_far):
    """The checkpoint's spec lists both tasks (names, prompts, statistics) and reads back whole; a policy reset with
    a task's prompt (or its name) acts in that task's units and width: on the same observation, "near"'s chunk is 2-D
    near 0-0.4 and "far"'s 1-D near 10-10.4. Measured: 0.05 (mean absolute) from each task's own demo actions; the
    bound 0.3 is under a third of the actions' range, while the other task's actions are 10 away. A prompt of
    neither task is refused, naming the tasks."""
    from motvla.inference.policy import Policy
    from motvla.inference.spec import PolicySpec

    meta, ramp = near_far
    spec = PolicySpec.from_dict(meta, "the run")
    assert spec.task_names == ("near-v1", "far-v1") and spec.task(prompt=PROMPTS["far"]).name == "far-v1"
    assert spec.action_expert.action_dim == 2 and spec.task("far-v1").action_dim == 1
    assert PolicySpec.from_dict(spec.to_dict(), "its dict") == spec  # written and read back whole
    policy = Policy.from_meta(meta)
    for name, how in (("near", {"task_prompt": PROMPTS["near"]}), ("far", {"task": "far-v1"})):
        policy.reset(seed=0, **how)
        assert policy.task.name == f"{name}-v1"
        policy.act({"state": ramp[0, : WIDTH[name]]})
        assert policy.last_chunk.shape == (4, WIDTH[name])
        assert _error(policy.last_chunk, ramp, name) < 0.3, (name, policy.last_chunk)
    with pytest.raises(ConfigError, match=r"none of this multitask policy's task prompts.*near-v1"):
        policy.reset(task_prompt="Dance.")


def test_a_served_multitask_policy_lists_its_tasks_and_the_prompt_picks_one(near_far):
    """``motvla serve``'s server over the same policy: its metadata lists the tasks; a client reset with a task's
    prompt (or its name) gets that task's actions, in its width; an unknown prompt is an error reply and the
    connection goes on."""
    from motvla.inference.policy import Policy
    from motvla.serving import PolicyServer, RemotePolicy, ServerError, ServerThread

    meta, ramp = near_far
    with ServerThread(PolicyServer(Policy.from_meta(meta), port=0)) as url, RemotePolicy(url) as remote:
        assert [t["name"] for t in remote.metadata["tasks"]] == ["near-v1", "far-v1"]
        for name, how in (("far", {"task_prompt": PROMPTS["far"]}), ("near", {"task": "near-v1"})):
            remote.reset(seed=0, **how)
            assert remote.task == f"{name}-v1"
            action = remote.act({"state": ramp[0, : WIDTH[name]]})
            assert action.shape == (WIDTH[name],) and abs(float(action[0]) - OFFSET[name]) < 0.3, (
                name,
                action,
            )
        with pytest.raises(ServerError, match="none of this multitask policy's task prompts"):
            remote.reset(task_prompt="Dance.")
        remote.reset(task_prompt=PROMPTS["near"])  # the connection goes on


@pytest.mark.sim
def test_motvla_evaluate_rolls_a_multitask_policy_out_on_each_of_its_tasks(tmp_path):
    """An exported two-task policy (PickCube-v1 and StackCube-v1, untrained) evaluated without ``--env``: one result
    per task, each episode reset with its own task's prompt (so with its statistics), in ManiSkill; ``--env`` of a
    task it was not trained on is refused, naming its tasks."""
    import dataclasses

    from helpers.serving import untrained_pickcube_policy
    from motvla.cli.evaluate import evaluate
    from motvla.inference.export import save_policy
    from motvla.inference.policy import Policy
    from motvla.sim.tasks import task

    base = untrained_pickcube_policy(use_images=False)
    d = base.spec.to_dict()
    d["tasks"] = [{"name": env, "env_id": env, "control_mode": "pd_ee_delta_pos",
                   "normalization": d["normalization"], "task_prompts": list(task(env).prompts)}
                  for env in ("PickCube-v1", "StackCube-v1")]  # fmt: skip
    from motvla.inference.spec import PolicySpec

    spec = PolicySpec.from_dict(d, "a two-task spec")
    policy = Policy(base.expert, dataclasses.replace(spec), seed=0)
    save_policy(policy, tmp_path / "policy")
    res = evaluate(str(tmp_path / "policy"), episodes=1, max_steps=4, out=str(tmp_path / "ev"))
    assert [r["env_id"] for r in res] == ["PickCube-v1", "StackCube-v1"]
    assert all(r["episodes"] == 1 and r["errors"] == 0 and r["env_steps"] == 4 for r in res), res
    with pytest.raises(ConfigError, match=r"no task on PegInsertionSide-v1.*PickCube-v1"):
        evaluate(str(tmp_path / "policy"), env=["PegInsertionSide-v1"], episodes=1, max_steps=2)
