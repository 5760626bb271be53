"""Small model pieces the loading, stage and export tests share: a tiny SigLIP directory and a fixed reasoning
probe."""

import torch

from motvla import preset

# a fixed 32 px image for the probes (its own generator: the same pixels whatever ran before)
PROBE_IMAGE = torch.rand(3, 32, 32, generator=torch.Generator().manual_seed(0))


def fast_hidden(model, state=None):
    """The fast-reasoning hidden states (h^DE) of a fixed two-prompt probe, one with an image."""
    out = model.eval().fast_reason(
        ["Describe the scene.", "What colour is the circle?"], [[], [PROBE_IMAGE]], state=state
    )
    return out.hidden


def tiny_siglip_dir(tmp_path, full=False):
    """The debug preset's vision tower as a random HF SigLIP saved in ``tmp_path``: a ``SiglipVisionModel``, or with
    ``full`` a whole ``SiglipModel`` (a tiny text tower beside it). Returns the directory and the vision model."""
    from transformers import SiglipConfig, SiglipModel, SiglipVisionModel

    v = preset("debug").vision  # the tower the debug preset builds
    if full:
        m = SiglipModel(
            SiglipConfig(
                vision_config=v.to_hf().to_dict(),
                text_config=dict(
                    hidden_size=32,
                    intermediate_size=64,
                    num_hidden_layers=1,
                    num_attention_heads=2,
                    vocab_size=100,
                ),
            )
        )
        vis = m.vision_model
    else:
        m = SiglipVisionModel(v.to_hf())
        vis = m
    m.save_pretrained(tmp_path)
    return tmp_path, vis
