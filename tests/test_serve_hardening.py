"""``motvla serve`` against misbehaving peers (issue #33): a message of nested empty arrays sent again and again, a
client that sends without reading, more connections than the server takes, every shape of ``Authorization`` header,
tokens no header can carry, states and images of the right size but the wrong shape, a policy that produces NaN;
and the client's side: a missing server, a wrong token, a server gone mid-session, a NaN or malformed reply.

Real sockets on loopback, real websockets clients (ours, openpi's, raw bytes where a client library would refuse to
send them) and a real Policy (tests/test_serve.py's tiny untrained one)."""

import gc
import logging
import math
import socket
import struct
import threading
import time
import tracemalloc

import numpy as np
import pytest
import torch

from helpers.serving import openpi_client, served_observations, served_policy
from motvla.serving import PolicyServer, RemotePolicy, ServerError, ServerThread
from motvla.serving.protocol import ProtocolError, packb, unpackb

TOKEN = "s3cret-Token_1"


@pytest.fixture(scope="module")
def policy():
    return served_policy()


def _nested_empty_arrays(n_bytes: int) -> bytes:
    """The issue's request: msgpack's smallest objects, empty arrays (one byte each), in 4 arrays of n_bytes / 4.
    Every single array is under msgpack's ``max_array_len``; decoded, each empty array is a Python list."""
    n = n_bytes // 4
    return b"\xdd" + struct.pack(">I", 4) + (b"\xdd" + struct.pack(">I", n) + b"\x90" * n) * 4


def _handshake(url: str, headers: list[bytes]) -> tuple[int, socket.socket]:
    """A websocket opening handshake with exactly these header lines (bytes: non-ASCII and repeated ones as a
    client library would not send them); returns the HTTP status and the socket."""
    host, port = url.removeprefix("ws://").split(":")
    s = socket.create_connection((host, int(port)), timeout=10)
    s.sendall(
        b"GET / HTTP/1.1\r\nHost: localhost\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
        b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
        + b"".join(h + b"\r\n" for h in headers)
        + b"\r\n"
    )
    head = b""
    while b"\r\n\r\n" not in head:
        chunk = s.recv(4096)
        if not chunk:
            break
        head += chunk
    return int(head.split(b" ", 2)[1]), s


def _frame(payload: bytes) -> bytes:
    """A binary frame as a client sends it (masked; the all-zero mask leaves the payload as it is, RFC 6455 5.3)."""
    return b"\x82\xff" + len(payload).to_bytes(8, "big") + b"\0\0\0\0" + payload


# ---------------------------------------------------------------------- the decoder


def test_the_decoder_bounds_objects_and_nesting_before_building_anything():
    attack = _nested_empty_arrays(1 << 20)  # a million empty arrays: a million lists (~100 MB) once decoded
    t0 = time.perf_counter()
    with pytest.raises(ProtocolError, match=r"more than \d+ msgpack objects"):
        unpackb(attack)
    # it stops at the limit (~1.5 ms here): 0.25 s leaves room for a loaded machine and is still a small part of
    # what decoding the whole message costs (0.7 s and 100 MB at a38464c)
    assert time.perf_counter() - t0 < 0.25
    deep = [1]
    for _ in range(14):
        deep = [deep]
    assert unpackb(packb({"x": deep}))["x"] == deep  # the 1 at depth 16 (the map is 0): the limit
    with pytest.raises(ProtocolError, match="nests deeper than 16"):
        unpackb(packb({"x": [deep]}))
    with pytest.raises(ProtocolError, match="msgpack objects"):  # numbers as a list: one object each
        unpackb(packb({"state": list(range(5000))}))
    big = np.zeros(1 << 20, np.float32)  # as an array: one object, however large
    np.testing.assert_array_equal(unpackb(packb({"state": big, "prompt": "go"}))["state"], big)


# ---------------------------------------------------------------------- one client misbehaving, the others served


def _p99_ms(c: RemotePolicy, obs: list[dict], deadline_s: float) -> float:
    """The client's p99 step latency (ms) over one episode of ``obs``; inf if it cannot finish by the deadline."""
    c.reset(seed=0)  # the same episode each time: the same steps plan a chunk (the slow ones)
    times, end = [], time.monotonic() + deadline_s
    for o in obs:
        t0 = time.perf_counter()
        c.act(o)
        times.append(time.perf_counter() - t0)
        if time.monotonic() > end:
            return math.inf
    return float(np.percentile(times, 99)) * 1e3


# The attacker: another process (as a remote client is), sending the nested-empty-arrays request as fast as it is
# answered while told "go" (saying "hit" at the first reply); after "spin" it sends nothing and keeps one core busy instead (the unloaded baseline's
# control: the machine is shared the same way, only the server's work on the attack is gone); at "stop" it prints
# how many replies it got and the first one.
_ATTACKER = r"""
import json, struct, sys, threading
from websockets.sync.client import connect

url, n = sys.argv[1], int(sys.argv[2]) // 4
attack = b"\xdd" + struct.pack(">I", 4) + (b"\xdd" + struct.pack(">I", n) + b"\x90" * n) * 4
go, stop = threading.Event(), threading.Event()


def control():
    for line in sys.stdin:
        if line.strip() == "go":
            go.set()
        elif line.strip() == "spin":
            go.clear()
        else:
            break
    stop.set()
    go.set()


threading.Thread(target=control, daemon=True).start()
replies, hit = [], False
with connect(url, max_size=None, compression=None, open_timeout=10) as ws:
    ws.recv()  # the metadata
    print("ready", flush=True)
    while True:
        if not go.is_set():
            while not go.is_set():
                pass  # spin: one core busy, as while attacking
            hit = False
        if stop.is_set():
            break
        ws.send(attack)
        replies.append(ws.recv(timeout=60))
        if not hit:  # the attack is under way: the measurement may start
            print("hit", flush=True)
            hit = True
print(json.dumps({"replies": len(replies), "first": replies[0] if replies else None}), flush=True)
"""


def test_another_clients_p99_step_stays_within_2x_while_one_sends_nested_empty_arrays_back_to_back(policy):
    """The issue's bound: another client's p99 step latency within 2x of its unloaded value while a client sends
    the nested-empty-arrays request as fast as it is answered (at a38464c each one stalled every client for about
    0.7 s per MiB: over 50x). 2x leaves what the attacker costs the server (its frames read, each refused in at
    most ~1.5 ms by the one worker, which answers in arrival order) and nothing like a stall.

    The attacker is another process, as a remote client is (in this process its sending thread would compete with
    the server for the interpreter lock, which a remote one does not). It still shares this machine's 2 cores with
    the server: attacking, it and the server's reading of its frames keep about one core busy, which on 2 cores with
    another test worker slowed the victim 3-7x in CI with nothing stalled. So the unloaded baseline is taken while
    the attacker keeps one core busy without sending: both measurements share the machine alike, and what differs
    is the server's work on the attack. The pair is taken up to 3 times: a busy machine can only slow a round,
    never hide a stall."""
    import json
    import subprocess
    import sys

    obs = served_observations(48)  # 12 of the 48 steps plan a chunk
    with ServerThread(PolicyServer(policy, port=0)) as url, RemotePolicy(url) as victim:
        _p99_ms(victim, obs, 30)  # warm-up
        attacker = subprocess.Popen([sys.executable, "-c", _ATTACKER, url, str(1 << 20)], stdin=subprocess.PIPE,
                                    stdout=subprocess.PIPE, text=True)  # fmt: skip

        def say(cmd: str) -> None:
            attacker.stdin.write(cmd + "\n")
            attacker.stdin.flush()

        rounds = []
        try:
            assert attacker.stdout.readline().strip() == "ready"
            for _ in range(3):
                say("spin")
                time.sleep(0.05)
                unloaded = _p99_ms(victim, obs, 30)
                say("go")
                assert attacker.stdout.readline().strip() == "hit"  # measured while the attack is running
                loaded = _p99_ms(victim, obs, deadline_s=4)
                rounds.append((unloaded, loaded))
                if loaded <= 2 * unloaded:
                    break
        finally:
            out, _ = attacker.communicate("stop\n", timeout=60)
    got = json.loads(out.strip().splitlines()[-1])
    unloaded, loaded = rounds[-1]
    assert loaded <= 2 * unloaded, f"p99 step ms (unloaded, under attack) per round: {rounds}"
    # the attack ran: each round was measured after its first reply (a loaded machine may answer few in a round)
    assert got["replies"] >= len(rounds), f"{got['replies']} attack requests answered"
    assert "msgpack objects" in got["first"], got["first"]  # each refused by the bound, named


def test_a_client_that_sends_without_reading_parks_a_few_messages_not_a_queue_of_them(policy):
    """While the model is busy (its lock held, as by another client's long dialogue), a client pipelines 40 frames
    of just under max_message_bytes. The server stops reading it once max_queue (1) frames wait: it then holds the
    waiting frame, the frame being read, the request in hand and its decoded copy, about 4 messages
    ((max_queue + 3) * max_message_bytes), measured with tracemalloc; websockets' default (16 frames) at a38464c
    held about 20. The bound allows 6."""
    max_msg = 1 << 20
    server = PolicyServer(policy, port=0, max_message_bytes=max_msg)
    frame = _frame(packb({"state": np.zeros(max_msg // 4 - 64, np.float32)}))  # refused, once answered
    with ServerThread(server) as url:
        status, sock = _handshake(url, [])
        assert status == 101

        def flood():
            try:
                for _ in range(40):
                    sock.sendall(frame)
            except OSError:
                pass  # the socket closed under it (the end of the test)

        gc.collect()
        tracemalloc.start()
        try:
            base = tracemalloc.get_traced_memory()[0]
            sender = threading.Thread(target=flood, daemon=True)
            with server._lock:
                sender.start()
                held, last, end = 0, -1, time.monotonic() + 5
                while time.monotonic() < end:  # until the server stops taking more (or 5 s)
                    time.sleep(0.25)
                    held = tracemalloc.get_traced_memory()[0] - base
                    if held == last and held > max_msg:
                        break
                    last = held
        finally:
            tracemalloc.stop()
            sender.join(30)  # the model free again, the server reads and refuses the rest
            sock.close()
    assert max_msg < held <= 6 * max_msg, f"the server holds {held / max_msg:.1f} messages for one connection"


def test_connections_beyond_max_connections_get_503_and_the_served_ones_go_on(policy):
    obs = served_observations(2)
    server = PolicyServer(policy, port=0, max_connections=2)
    with ServerThread(server) as url:
        a, b = RemotePolicy(url), RemotePolicy(url)
        with pytest.raises(ServerError, match=r"is full .*max_connections") as e:
            RemotePolicy(url)
        assert isinstance(e.value, ConnectionError)  # what a caller catching network errors expects
        assert _handshake(url, [])[0] == 503
        a.reset(seed=1)
        assert [a.act(o).shape for o in obs] == [(4,), (4,)]  # the served connections are untouched
        b.close()
        deadline = time.monotonic() + 10
        while server.connections > 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        with RemotePolicy(url) as c:  # a freed place is taken again
            c.reset()
        a.close()


# ---------------------------------------------------------------------- tokens


def test_a_token_no_header_can_carry_is_refused_at_start_up(policy, tmp_path):
    from motvla.cli.deploy import serve

    for bad in ("pässwort", "two words", "tab\there", ""):
        with pytest.raises(ValueError, match=r"token .*(printable ASCII|empty)"):
            PolicyServer(policy, token=bad)
    # before the checkpoint is read (there is none here): named at once, not after loading a model
    with pytest.raises(ValueError, match=r"token .*printable ASCII"):
        serve(checkpoint=str(tmp_path / "no-such-checkpoint"), token="pässwort")
    with pytest.raises(ValueError, match=r"token .*printable ASCII"):
        RemotePolicy("ws://127.0.0.1:1", token="pässwort")


def test_every_authorization_header_but_the_token_gets_401_and_no_traceback(policy, caplog):
    caplog.set_level(logging.DEBUG, logger="websockets")
    refused = {
        "missing": [],
        "wrong token": [b"Authorization: Api-Key wrong"],
        "token's prefix": [f"Authorization: Api-Key {TOKEN[:-1]}".encode()],
        "other scheme": [f"Authorization: Basic {TOKEN}".encode()],
        "no scheme": [f"Authorization: {TOKEN}".encode()],
        "empty": [b"Authorization: "],
        "repeated": [f"Authorization: Api-Key {TOKEN}".encode()] * 2,
        "repeated, one wrong": [f"Authorization: Api-Key {TOKEN}".encode(), b"Authorization: Api-Key wrong"],
        "non-ASCII, UTF-8": [f"Authorization: Api-Key {TOKEN}é".encode()],
        "non-ASCII, ISO-8859-1": [f"Authorization: Api-Key {TOKEN}é".encode("latin-1")],
        "bytes no encoding decodes": [b"Authorization: Api-Key \xff\xfe\x80"],
    }
    accepted = {
        "Api-Key": [f"Authorization: Api-Key {TOKEN}".encode()],
        "Bearer": [f"Authorization: Bearer {TOKEN}".encode()],
        "scheme in lower case": [f"authorization: api-key {TOKEN}".encode()],
    }
    with ServerThread(PolicyServer(policy, port=0, token=TOKEN)) as url:
        got = {}
        for name, headers in {**refused, **accepted}.items():
            status, s = _handshake(url, headers)
            s.close()
            got[name] = status
        with RemotePolicy(url, token=TOKEN) as c:  # and our own client, after all that
            c.reset()
    assert got == {**dict.fromkeys(refused, 401), **dict.fromkeys(accepted, 101)}
    assert "Traceback" not in caplog.text
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text


def test_evaluate_names_a_missing_server_or_a_wrong_token_in_one_line(policy, capsys):
    """``motvla evaluate ws://...`` (RemotePolicy): one line naming the address and the fix, not a traceback."""
    from motvla.cli import main

    with pytest.raises(SystemExit) as e:
        main(["evaluate", "ws://127.0.0.1:1"])  # nothing listens on port 1
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1, err
    assert "no policy server at ws://127.0.0.1:1" in err and "motvla serve" in err
    with ServerThread(PolicyServer(policy, port=0, token=TOKEN)) as url, pytest.raises(SystemExit) as e:
        main(["evaluate", url, "--token", "wrong"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1, err
    assert f"the policy server at {url} refused the token" in err and "--token" in err


def test_a_server_gone_mid_session_is_a_named_error(policy):
    obs = served_observations(1)[0]
    with ServerThread(PolicyServer(policy, port=0)) as url:
        c = RemotePolicy(url)
        c.reset()
    with pytest.raises(ServerError, match=f"the policy server at {url} closed the connection") as e:
        c.act(obs)
    assert isinstance(e.value, ConnectionError)


# ---------------------------------------------------------------------- shapes and non-finite actions


@pytest.fixture(scope="module")
def reasoning_policy():
    from motvla import MoTVLA

    torch.manual_seed(0)
    return served_policy(MoTVLA.from_preset("debug").eval())


def test_a_state_or_image_of_the_right_size_but_the_wrong_shape_is_refused_by_name(reasoning_policy):
    o = served_observations(1)[0]
    with ServerThread(PolicyServer(reasoning_policy, port=0)) as url:
        c = openpi_client(url)
        for state in (o["state"].reshape(5, 5), o["state"][None]):  # 25 values, not a (25,) state
            with pytest.raises(RuntimeError, match=r"'state' must be 1-D, shape \(25,\)"):
                c.infer({"state": state, "rgb": o["rgb"]})
        for image, shape in (
            (np.zeros((0, 0, 3), np.uint8), r"\[0, 0, 3\]"),
            (np.zeros((5, 5, 7), np.uint8), r"\[5, 5, 7\]"),
        ):
            with pytest.raises(RuntimeError, match=rf"'image' must be a non-empty \(H, W, 3\).*got {shape}"):
                c.infer(
                    {
                        "type": "dialogue",
                        "prompt": "What is on the table?",
                        "image": image,
                        "max_new_tokens": 2,
                    }
                )
        chw = c.infer({"type": "dialogue", "prompt": "What is on the table?", "image": o["rgb"].transpose(2, 0, 1),
                       "max_new_tokens": 2})  # fmt: skip
        hwc = c.infer(
            {"type": "dialogue", "prompt": "What is on the table?", "image": o["rgb"], "max_new_tokens": 2}
        )
        assert chw["text"] == hwc["text"]  # (3, H, W) is read as the same image
        assert c.infer({"state": o["state"], "rgb": o["rgb"]})["actions"].shape == (4, 4)  # and it goes on


def test_a_policy_producing_nan_gets_an_error_reply_and_the_server_goes_on():
    broken = served_policy()
    with torch.no_grad():
        for p in broken.expert.parameters():
            p.fill_(float("nan"))
    o = served_observations(1)[0]
    with ServerThread(PolicyServer(broken, port=0)) as url:
        ours, theirs = RemotePolicy(url), openpi_client(url)
        ours.reset()
        with pytest.raises(ServerError, match=r"non-finite|NaN"):
            ours.act(o)
        with pytest.raises(
            RuntimeError, match=r"non-finite|NaN"
        ):  # openpi's client gets no NaN action either
            theirs.infer(o)
        # both connections and the server go on
        assert theirs.infer({"type": "metadata"})["action_dim"] == 4
        ours.reset(seed=2)
        with RemotePolicy(url) as another:
            another.reset()
        ours.close()


def test_the_client_refuses_a_non_finite_or_malformed_reply_from_any_server():
    """RemotePolicy talks to any openpi websocket server: a reply holding NaN, or no (n, action_dim) actions, is an
    error naming it, never an action."""
    from websockets.sync.server import serve

    meta = {"action_dim": 4, "state_keys": ["state"], "env_id": "PickCube-v1"}
    replies = [
        {"actions": np.array([[0.1, np.nan, 0.0, 0.0]], np.float32), "needs_image": False, "t": 1},
        {"actions": np.full((1, 4), np.inf, np.float32), "needs_image": False, "t": 2},
        {"needs_image": False},
        {"actions": np.zeros((1, 3), np.float32), "needs_image": False},
        {"actions": np.full((2, 4), 0.5, np.float32), "needs_image": False, "t": 3},
    ]

    def handler(ws):
        ws.send(packb(meta))
        for _, reply in zip(ws, replies, strict=False):
            ws.send(packb(reply))

    with serve(handler, "127.0.0.1", 0) as srv:
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        url = f"ws://127.0.0.1:{srv.socket.getsockname()[1]}"
        with RemotePolicy(url) as c:
            obs = {"state": np.zeros(25, np.float32)}
            for _ in range(2):
                with pytest.raises(ServerError, match=f"{url} replied with a non-finite action"):
                    c.act(obs)
            for _ in range(2):
                with pytest.raises(ServerError, match=r"without an \(n, 4\) numeric 'actions' array"):
                    c.act(obs)
            np.testing.assert_array_equal(c.act(obs), np.full(4, 0.5, np.float32))
        srv.shutdown()
