"""A worker of the parallel evaluation keeps its policy across chunks of one checkpoint and reloads it for another
(``motvla evaluate '[a.ckpt, b.ckpt]' --workers N`` shares one pool across checkpoints)."""

import pickle
from functools import partial

import motvla.sim.parallel as par

LOADS: list[str] = []


def _load(path: str, n_action_steps: int | None = None) -> dict:
    LOADS.append(path)
    return {"policy": path, "n": n_action_steps}


def test_a_worker_reloads_only_for_another_loader(monkeypatch):
    monkeypatch.setattr(par, "rollout", lambda policy, env_id, seeds, **kw: policy)
    monkeypatch.setattr(par, "_POLICY", None)
    LOADS.clear()
    a = partial(_load, "a.ckpt", n_action_steps=4)
    again = pickle.loads(pickle.dumps(a))  # each chunk arrives as a new, unpickled partial
    assert par.rollout_chunk(a, "PickCube-v1", [1], {}) == {"policy": "a.ckpt", "n": 4}
    assert par.rollout_chunk(again, "PickCube-v1", [2], {})["policy"] == "a.ckpt"
    assert LOADS == ["a.ckpt"]  # loaded once for both chunks of the same checkpoint
    assert (
        par.rollout_chunk(partial(_load, "b.ckpt", n_action_steps=4), "PickCube-v1", [1], {})["policy"]
        == "b.ckpt"
    )
    assert par.rollout_chunk(partial(_load, "b.ckpt", n_action_steps=8), "PickCube-v1", [1], {})["n"] == 8
    assert LOADS == ["a.ckpt", "b.ckpt", "b.ckpt"]
