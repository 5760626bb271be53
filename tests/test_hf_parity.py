"""The generalist path equals transformers' Qwen2ForCausalLM on the same weights (fp32, GQA)."""

import torch
from transformers import Qwen2ForCausalLM

from motvla import MoTVLA


def _pair(hf_qwen2_dir):
    ours = MoTVLA.from_generalist(hf_qwen2_dir).eval()
    ref = Qwen2ForCausalLM.from_pretrained(hf_qwen2_dir, attn_implementation="eager").eval()
    return ours, ref


def test_logits_match_hf(hf_qwen2_dir):
    ours, ref = _pair(hf_qwen2_dir)
    input_ids, layout, _ = ours.encode(["Describe the scene in detail.", "Hi"])
    with torch.no_grad():
        got = ours.generalist_logits(input_ids, layout)
        want = ref(
            input_ids=input_ids, attention_mask=layout.valid.long(), position_ids=layout.position_ids
        ).logits
    valid = layout.valid
    assert got.shape == want.shape
    diff = (got - want)[valid].abs().max().item()
    assert diff < 1e-4, diff
    # The logits are far from trivial: a wrong layer would move them by much more than the tolerance.
    assert want[valid].std() > 0.1


def test_slow_reason_equals_hf_generate(hf_qwen2_dir):
    ours, ref = _pair(hf_qwen2_dir)
    prompts = ["What colour is the cube on the left?", "Count the shapes."]
    result = ours.slow_reason(prompts, max_new_tokens=16)
    input_ids, layout, _ = ours.encode(prompts)
    eos = list(ours.prompts.eos_ids)
    with torch.no_grad():
        gen = ref.generate(
            input_ids=input_ids,
            attention_mask=layout.valid.long(),
            max_new_tokens=16,
            do_sample=False,
            eos_token_id=eos,
            pad_token_id=ours.prompts.pad_id,
        )[:, input_ids.shape[1] :]
    for b in range(len(prompts)):
        want = []
        for t in gen[b].tolist():
            if t in eos:
                break
            want.append(t)
        assert result.token_ids[b] == want
        assert result.text[b] == ours.tokenizer.decode(want, skip_special_tokens=True)
    assert max(len(t) for t in result.token_ids) == 16  # the comparison ran over 16 tokens
