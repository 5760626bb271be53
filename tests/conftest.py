import warnings

import pytest
import torch

from motvla.model.prompting import load_tokenizer

warnings.filterwarnings("ignore", message=".*flex_attention.*")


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
