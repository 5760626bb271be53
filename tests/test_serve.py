"""``motvla serve``: real websocket clients on loopback (ours and openpi-client's) against a real Policy: the same
actions as the local Policy, reasoning and dialogue through the server, bad requests named while the server goes on,
tokens, message size, several clients, a client gone mid-request, /healthz and SIGTERM."""

import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import torch

from helpers.serving import openpi_client, served_observations, served_policy, untrained_pickcube_policy
from motvla.inference.policy import Policy
from motvla.serving import PolicyServer, RemotePolicy, ServerError, ServerThread
from motvla.serving.protocol import ProtocolError, packb, unpackb


def _local_actions(policy, obs, seed, prompt=None):
    p = policy.fork()
    p.reset(task_prompt=prompt, seed=seed)
    return np.stack([p.act(o) for o in obs])


@pytest.fixture(scope="module")
def policy():
    return served_policy()


def test_both_clients_get_the_local_policys_actions(policy):
    obs = served_observations(10)
    want = _local_actions(policy, obs, seed=3)
    with ServerThread(PolicyServer(policy, port=0)) as url:
        with RemotePolicy(url) as ours:
            assert ours.metadata["action_dim"] == 4 and ours.metadata["state_keys"] == ["state"]
            ours.reset(seed=3)
            got = np.stack([ours.act(o) for o in obs])
            np.testing.assert_array_equal(got, want)
            assert ours.last_reply["t"] == 10 and ours.last_reply["server_timing"]["infer_ms"] > 0
        # openpi's own client, unchanged: observation dicts in, `actions` chunks out
        theirs = openpi_client(url)
        meta = theirs.get_server_metadata()
        assert meta["protocol"] == "openpi-websocket-msgpack" and meta["action_horizon"] == 8
        replies = [theirs.infer(o) for o in obs]  # a new connection: a new episode with the default seed 0
        want0 = _local_actions(policy, obs, seed=0)
        np.testing.assert_array_equal(np.stack([r["actions"][0] for r in replies]), want0)
        # a chunk is planned every n_action_steps; its executed part is what the steps after it return
        assert [r["planned"] for r in replies] == [True, False, False, False] * 2 + [True, False]
        np.testing.assert_array_equal(replies[0]["actions"], want0[:4])
        assert replies[0]["chunk"].shape == (8, 4) and replies[4]["actions"].shape == (4, 4)
        np.testing.assert_array_equal(replies[0]["chunk"][:4], want0[:4])


def test_bad_requests_are_named_and_the_server_goes_on(policy):
    obs = served_observations(2)
    with ServerThread(PolicyServer(policy, port=0)) as url:
        c = openpi_client(url)
        bad = [
            ({"state": obs[0]["state"][:3], "rgb": obs[0]["rgb"]}, "'state' has 3 values"),
            (
                {"state": obs[0]["state"], "rgb": obs[0]["rgb"], "gripper": 1.0},
                "unknown observation key 'gripper'",
            ),
            ({"state": obs[0]["state"], "rgb": obs[0]["rgb"].astype(np.float32)}, "must be uint8"),
            ({"state": obs[0]["state"], "rgb": obs[0]["rgb"][:16]}, r"must be a \(32, 32, 3\)"),
            ({"state": np.full(25, np.nan, np.float32), "rgb": obs[0]["rgb"]}, "NaN or inf"),
            ({"state": np.array(["a"] * 25), "rgb": obs[0]["rgb"]}, "numeric array"),
            ({"rgb": obs[0]["rgb"]}, r"has no \['state'\]"),
            ({"state": obs[0]["state"]}, "needs 'rgb'"),
            ({"type": "fly"}, "unknown request type 'fly'"),
            ({"type": "dialogue", "prompt": "hi"}, "no stage-1 backbone"),
            ({"type": "reset", "seed": -1}, "'seed' must be an integer >= 0"),
        ]
        for req, msg in bad:
            with pytest.raises(RuntimeError, match=msg):
                c.infer(req)
        c._ws.send(b"\xc1 not msgpack")  # the raw frame a broken client could send
        assert "not msgpack" in c._ws.recv()
        c._ws.send("a text frame")
        assert "binary msgpack frame" in c._ws.recv()
        # still serving, on the same connection, and its episode is untouched by the refused requests
        got = np.stack([c.infer(o)["actions"][0] for o in obs])
        np.testing.assert_array_equal(got, _local_actions(policy, obs, seed=0))


def test_a_wrong_or_missing_token_is_refused_before_any_model_work(policy):
    calls = []
    server = PolicyServer(policy, port=0, token="s3cret")
    real = server.handle
    server.handle = lambda *a: calls.append(1) or real(*a)
    with ServerThread(server) as url:
        for token in (None, "wrong"):
            with pytest.raises(PermissionError, match="refused the token"):
                RemotePolicy(url, token=token)
        from websockets.exceptions import InvalidStatus

        with pytest.raises(InvalidStatus, match="401"):
            openpi_client(url, api_key="wrong")
        assert calls == []
        assert openpi_client(url, api_key="s3cret").infer(served_observations(1)[0])["actions"].shape[1] == 4
        with RemotePolicy(url, token="s3cret") as c:
            c.reset()
        health = urllib.request.urlopen(url.replace("ws://", "http://") + "/healthz", timeout=10)
        assert health.status == 200 and health.read() == b"OK\n"  # no token needed to ask whether it is up


def test_an_oversize_message_closes_that_connection_only(policy):
    from websockets.exceptions import ConnectionClosed

    with ServerThread(PolicyServer(policy, port=0, max_message_bytes=64 << 10)) as url:
        big, small = openpi_client(url), openpi_client(url)
        with pytest.raises(ConnectionClosed) as e:
            big.infer({"state": np.zeros(25, np.float32), "rgb": np.zeros((200, 200, 3), np.uint8)})
        assert e.value.rcvd.code == 1009  # message too big
        assert small.infer(served_observations(1)[0])["actions"].shape == (4, 4)


def test_concurrent_clients_keep_their_own_episodes_and_a_dropped_one_disturbs_none(policy):
    runs = {s: served_observations(8, seed=s) for s in (1, 2, 3)}
    want = {s: _local_actions(policy, o, seed=s) for s, o in runs.items()}
    server = PolicyServer(policy, port=0)
    with ServerThread(server) as url:
        got, errors = {}, []

        def client(s):
            try:
                with RemotePolicy(url) as c:
                    c.reset(seed=s)
                    got[s] = np.stack([c.act(o) for o in runs[s]])
            except Exception as e:  # pragma: no cover - reported below
                errors.append(e)

        def dropper():  # sends a request and goes away before the reply
            c = openpi_client(url)
            c._ws.send(packb(runs[1][0]))
            c._ws.close()

        threads = [threading.Thread(target=client, args=(s,)) for s in runs] + [
            threading.Thread(target=dropper)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        assert not errors, errors
        for s in runs:
            np.testing.assert_array_equal(
                got[s], want[s]
            )  # interleaved with the others, each its own episode
        deadline = time.monotonic() + 10
        while server.connections and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.connections == 0  # every session ended, the dropped one too


def test_prompt_reset_key_mapping_and_chw_images(policy):
    obs = served_observations(3)
    server = PolicyServer(
        policy, port=0, keys={"observation.state": "state", "observation.images.base": "rgb"}
    )
    with ServerThread(server) as url:
        c = openpi_client(url)
        lerobot = [{"observation.state": o["state"], "observation.images.base": o["rgb"].transpose(2, 0, 1)}
                   for o in obs]  # fmt: skip
        got = np.stack([c.infer(o)["actions"][0] for o in lerobot])
        np.testing.assert_array_equal(got, _local_actions(policy, obs, seed=0))
        c.infer({"type": "reset", "seed": 5})
        got5 = np.stack([c.infer(o)["actions"][0] for o in lerobot])
        np.testing.assert_array_equal(got5, _local_actions(policy, obs, seed=5))
    with pytest.raises(ValueError, match="unknown observation keys"):
        PolicyServer(policy, keys={"observation.state": "joint_state"})


def test_reasoning_and_dialogue_through_the_server():
    from motvla import MoTVLA

    torch.manual_seed(0)
    backbone = MoTVLA.from_preset("debug").eval()
    policy = served_policy(backbone)
    obs = served_observations(5)
    local = policy.fork()
    local.reset(seed=0)
    want = np.stack([local.act(o) for o in obs])
    image = obs[0]["rgb"]
    want_text = policy.dialogue("What is on the table?", image=image, max_new_tokens=6)
    with ServerThread(PolicyServer(policy, port=0)) as url, RemotePolicy(url) as c:
        assert c.metadata["reasons"] and c.metadata["dialogue"]
        c.reset(seed=0)
        got = np.stack([c.act(o) for o in obs])
        np.testing.assert_array_equal(got, want)
        assert c.reasoning == local.reasoning  # the fast-reasoning text of the last plan
        assert c.dialogue("What is on the table?", image=image, max_new_tokens=6) == want_text
        # a new prompt in an observation starts a new episode with it (openpi clients send the prompt every step)
        r = c._call({**obs[0], "prompt": "Pick up the blue cube."})
        assert r["t"] == 1 and r["planned"]
        with pytest.raises(ServerError, match="max_new_tokens"):
            c._call({"type": "dialogue", "prompt": "hi", "max_new_tokens": 100_000})


def test_protocol_refuses_arrays_it_cannot_trust():
    import msgpack

    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    np.testing.assert_array_equal(unpackb(packb({"x": a}))["x"], a)
    assert unpackb(packb({"n": np.int64(3)}))["n"] == 3
    lying = msgpack.packb(
        {"x": {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "<f4", b"shape": [3, 3]}}
    )
    with pytest.raises(ProtocolError, match="does not hold 8 bytes"):
        unpackb(lying)
    pickled = msgpack.packb(
        {"x": {b"__ndarray__": True, b"data": b"\x00" * 8, b"dtype": "|O", b"shape": [1]}}
    )
    with pytest.raises(ProtocolError, match="object, void and complex"):
        unpackb(pickled)
    with pytest.raises(TypeError, match="cannot send"):
        packb({"x": object()})


def test_the_serve_command_stops_cleanly_on_sigterm(tmp_path):
    """``motvla serve`` in its own process: it answers /healthz, a client plays it, and SIGTERM stops it (exit 0)."""
    from motvla.inference.export import save_policy

    policy = served_policy()
    d = save_policy(policy, tmp_path / "policy")
    assert not Policy.from_checkpoint(d).expert.training  # loads back without Lightning
    proc = subprocess.Popen([sys.executable, "-m", "motvla.cli", "serve", "--checkpoint", str(d), "--port", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    try:
        line = ""
        deadline = time.monotonic() + 120
        while "ws://" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "the server exited before listening"
        url = "ws://" + line.split("ws://")[1].split()[0]
        with RemotePolicy(url) as c:
            c.reset(seed=3)
            got = np.stack([c.act(o) for o in served_observations(4)])
        np.testing.assert_array_equal(got, _local_actions(policy, served_observations(4), seed=3))
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0
        assert "stopped" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    with pytest.raises(ConnectionError, match="no policy server"):
        RemotePolicy(url, timeout=2)
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(url.replace("ws://", "http://") + "/healthz", timeout=2)


@pytest.mark.sim
def test_a_served_policy_plays_pickcube_exactly_as_the_local_one(tmp_path):
    """rollout() and ``motvla evaluate ws://...`` on a served policy: the same frames, step by step, as the local
    policy on the same seeds (the frames differ as soon as one action does)."""
    import json

    from motvla.cli.evaluate import evaluate
    from motvla.sim.rollout import eval_seeds, rollout

    policy = untrained_pickcube_policy(env_id="PickCube-v1")
    seeds = eval_seeds(2)
    local = rollout(policy.fork(), "PickCube-v1", seeds, max_steps=12, video_episodes=2, progress=False)
    with ServerThread(PolicyServer(policy, port=0)) as url:
        with RemotePolicy(url) as remote:
            served = rollout(remote, "PickCube-v1", seeds, max_steps=12, video_episodes=2, progress=False)
        for a, b in zip(local["videos"], served["videos"], strict=True):
            assert a.shape == (12, 64, 64, 3) and np.array_equal(a, b)
        assert served["clipped_steps"] == local["clipped_steps"]
        res = evaluate(url, env=["PickCube-v1"], episodes=2, max_steps=12, out=str(tmp_path / "ev"))
        written = json.loads((tmp_path / "ev" / "results.json").read_text())[0]
        assert written["checkpoint"] == url and res[0]["per_episode"] == local["per_episode"]
        with pytest.raises(ValueError, match="are the server's"):
            evaluate(url, episodes=1, sampler="ddpm")
