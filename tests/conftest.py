import os
import warnings

import pytest
import torch

from helpers import artifacts
from helpers.shared import build_once
from motvla.model.prompting import load_tokenizer

warnings.filterwarnings("ignore", message=".*flex_attention.*")


def pytest_configure(config):
    """Under pytest-xdist (scripts/test.sh runs 2 workers on this 2-core machine) each worker and the processes its
    tests start compute on one thread, so the workers do not oversubscribe the cores (MOTVLA_TEST_THREADS to
    change it)."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        threads = os.environ.get("MOTVLA_TEST_THREADS", "1")
        os.environ["OMP_NUM_THREADS"] = threads
        torch.set_num_threads(int(threads))


def flat(d, prefix=""):
    """A nested config dict as {dotted.key: value} (lists kept whole): configs compared key by key."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.update(flat(v, key + ".") if isinstance(v, dict) else {key: v})
    return out


def make_trainer(root, max_steps, **kw):
    """A quiet CPU Lightning Trainer for the stage tests (no logger, no progress bar, no model summary)."""
    import lightning as L

    return L.Trainer(
        accelerator="cpu",
        max_steps=max_steps,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=root,
        **kw,
    )


@pytest.fixture(scope="session")
def tokenizer():
    return load_tokenizer()


# ------------------------------------------------------------------ artifacts built once per run (helpers/shared.py)


@pytest.fixture(scope="session")
def data(tmp_path_factory):
    """Stage-2 shards: 4 training and 2 held-out demo-like episodes with PickCube-v1's dimensions."""
    return build_once(tmp_path_factory, "ae_data", artifacts.write_ae_data)


@pytest.fixture(scope="session")
def stage1(tmp_path_factory):
    """A stage-1 checkpoint of the debug preset after 2 steps with the state token (what stage 2 loads)."""
    return build_once(tmp_path_factory, "stage1", artifacts.train_stage1) / "last.ckpt"


@pytest.fixture(scope="session")
def shapes(tmp_path_factory):
    """Procedural VQA shards: 96 training, 32 held-out samples."""
    return build_once(tmp_path_factory, "shapes", artifacts.write_shapes)


@pytest.fixture(scope="session")
def features(tmp_path_factory, stage1):
    """Episodes for the multi-process stage-2 runs and their h^DE cache under ``stage1`` (``episodes``, ``features``)."""
    return build_once(tmp_path_factory, "features", lambda d: artifacts.write_features(d, stage1))


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def tiny_qwen2_config(**kw):
    from transformers import Qwen2Config

    cfg = dict(
        vocab_size=151936,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,  # GQA
        max_position_embeddings=512,
        rope_theta=10000.0,
        tie_word_embeddings=True,
        use_sliding_window=False,
    )
    cfg.update(kw)
    return Qwen2Config(**cfg)


@pytest.fixture(scope="session")
def hf_qwen2_dir(tmp_path_factory, tokenizer):
    """A random tiny Qwen2ForCausalLM saved with save_pretrained, with the tokenizer."""
    from transformers import Qwen2ForCausalLM

    torch.manual_seed(1)
    model = Qwen2ForCausalLM(tiny_qwen2_config())
    # A wider init than HF's 0.02 so that logits differ clearly between tokens (a stricter parity test).
    with torch.no_grad():
        for n, p in model.named_parameters():
            if p.ndim == 2:
                p.normal_(0, 0.1)
            elif "norm" in n:
                p.uniform_(0.5, 1.5)
            else:
                p.normal_(0, 0.1)
    d = tmp_path_factory.mktemp("qwen2")
    model.save_pretrained(d)
    tokenizer.save_pretrained(d)
    return d
