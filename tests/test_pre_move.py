"""What users have on disk from before #34's package move (tests/fixtures/pre_move, made with the code of a38464c
by its make_fixtures.py) keeps loading and acting the same: a stage-2 checkpoint on its stage-1 backbone, an
exported policy, and a stage file whose class paths that code wrote. The old import paths are used on purpose."""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

FIXTURES = Path(__file__).parent / "fixtures" / "pre_move"


def first_actions(policy, got: dict) -> np.ndarray:
    out = []
    for k in range(len(got["state"])):
        policy.reset(seed=0)
        out.append(policy.act({key: got[key][k] for key in ("state", "extra", "privileged", "rgb")}))
    return np.stack(out)


@pytest.mark.parametrize("which", ["motvla", "dp"])
def test_a_pre_move_policy_gives_the_actions_it_gave(which):
    """The same first action for each of three fixed observations as a38464c's code gave (a fixed seed: the
    sampler's noise is the same draw). 1e-5 absolute leaves float32 summation order (thread counts) and nothing
    else: a changed default, normalisation or conditioning moves actions by 1e-3 or more."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from motvla.policy import Policy  # the path a38464c had
    got = dict(np.load(FIXTURES / "actions.npz"))
    if which == "motvla":
        policy = Policy.from_checkpoint(FIXTURES / "stage2.ckpt", backbone_ckpt=str(FIXTURES / "stage1.ckpt"))
    else:
        policy = Policy.from_checkpoint(FIXTURES / "policy_dp")
    np.testing.assert_allclose(first_actions(policy, got), got[which], rtol=0, atol=1e-5)


def test_old_module_paths_are_the_new_modules():
    """One module object under both names (isinstance and monkeypatching see the same classes), with a
    DeprecationWarning naming the new path."""
    import motvla.inference.policy
    import motvla.train.ae_dp

    with pytest.warns(DeprecationWarning, match=r"motvla\.stages\.ae_dp moved to motvla\.train\.ae_dp"):
        import motvla.stages.ae_dp as old_stage
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        from motvla.callbacks.rollout import RolloutEvaluation
        from motvla.policy import Policy
    assert old_stage is motvla.train.ae_dp
    assert old_stage.__spec__.name == "motvla.train.ae_dp"  # the module keeps its own spec
    assert Policy is motvla.inference.policy.Policy
    from motvla.train.callbacks.rollout import RolloutEvaluation as New

    assert RolloutEvaluation is New


def test_a_pre_move_stage_file_still_names_classes_that_exist(capsys):
    """The stage file a38464c's stage 2 ran (class paths motvla.stages.*, motvla.callbacks.*, motvla.data.*)
    parses and resolves every class: --print_config instantiates nothing but imports each class_path."""
    from motvla.cli import main

    text = (FIXTURES / "ae_dp.yaml").read_text()
    assert "motvla.stages.ae_dp.ActionExpertDP" in text and "motvla.callbacks." in text  # the old paths
    with pytest.raises(SystemExit) as e:
        main(["fit", "--config", str(FIXTURES / "ae_dp.yaml"), "--print_config"])
    assert e.value.code in (0, None)
    out = capsys.readouterr().out
    assert "ActionExpertDP" in out and "hde: online" in out


def test_the_fixtures_were_made_with_the_pre_move_code():
    made = json.loads((FIXTURES / "made_with.json").read_text())
    assert made["commit"] == "a38464c"
