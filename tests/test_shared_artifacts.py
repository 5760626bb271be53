"""tests/helpers/shared.py: what many tests read is built once per run, also by pytest-xdist workers at once."""

import subprocess
import sys
from pathlib import Path

import pytest

from helpers.shared import build_once

HELPERS = Path(__file__).parent / "helpers"

# one "worker": its temporary directory is <run>/popen-<name>, as under xdist; the build takes a second and counts
WORKER = """
import sys, time
from pathlib import Path
sys.path.insert(0, {helpers!r})
from helpers_shared import build_once

class Factory:
    def getbasetemp(self):
        return Path({run!r}) / "popen-{name}"

def build(d):
    with open({count!r}, "a") as f:
        f.write("built\\n")
    time.sleep(1)
    (d / "payload").write_text("{name}")

print(build_once(Factory(), "artifact", build))
"""


def test_an_artifact_is_built_once_by_workers_asking_at_the_same_time(tmp_path):
    run, count = tmp_path / "run", tmp_path / "count"
    for name in ("gw0", "gw1"):
        (run / f"popen-{name}").mkdir(parents=True)
    (tmp_path / "helpers_shared.py").write_text((HELPERS / "shared.py").read_text())
    procs = []
    for name in ("gw0", "gw1"):
        code = WORKER.format(helpers=str(tmp_path), run=str(run), name=name, count=str(count))
        env = {"PYTEST_XDIST_WORKER": name, "PATH": "/usr/bin:/bin"}
        procs.append(
            subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=env)
        )
    outs = [p.communicate(timeout=60)[0].strip() for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    assert outs[0] == outs[1] == str(run / "shared" / "artifact")  # the run's directory, not a worker's
    assert count.read_text() == "built\n"  # one build; the other worker waited for it


def test_a_failed_build_is_rebuilt_from_scratch_and_a_finished_one_is_reused(tmp_path_factory):
    calls = []

    def broken(d):
        (d / "half").write_text("written before the failure")
        raise RuntimeError("killed mid-build")

    def build(d):
        calls.append(d)
        assert not (d / "half").exists()  # what the failed build left was removed
        (d / "whole").write_text("ok")

    with pytest.raises(RuntimeError, match="killed mid-build"):
        build_once(tmp_path_factory, "flaky", broken)
    d = build_once(tmp_path_factory, "flaky", build)
    assert (d / "whole").read_text() == "ok" and len(calls) == 1
    assert build_once(tmp_path_factory, "flaky", build) == d and len(calls) == 1
