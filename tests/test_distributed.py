"""Sharded and multi-process behaviour on CPU (2 processes over gloo)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from motvla.data import write_shards
from motvla.data.formats import VQA_FORMAT
from motvla.data.procedural import procedural_sample

HELPERS = Path(__file__).parent / "helpers"


@pytest.mark.distributed
def test_ddp_ranks_and_workers_split_the_shards(tmp_path):
    write_shards(
        tmp_path / "shards",
        lambda i: procedural_sample(i, image_size=32),
        48,
        fmt=VQA_FORMAT,
        samples_per_shard=6,
        progress=False,
    )
    out = tmp_path / "out"
    out.mkdir()
    r = subprocess.run(
        [sys.executable, str(HELPERS / "ddp_read_keys.py"), str(tmp_path / "shards"), str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    a = json.loads((out / "rank0.json").read_text())
    b = json.loads((out / "rank1.json").read_text())
    assert len(a) == len(set(a)) == 24 and len(b) == len(set(b)) == 24
    assert not set(a) & set(b)
    assert len(set(a) | set(b)) == 48
