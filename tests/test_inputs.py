"""Bad input gives clear errors that name the problem and the fix."""

import numpy as np
import pytest
import torch

from motvla import MoTVLA


@pytest.fixture(scope="module")
def model():
    return MoTVLA.from_preset("debug").eval()


def test_wrong_image_size(model):
    with pytest.raises(ValueError, match=r"image 0 is 48x40 .*expects 32x32.*resize"):
        model.fast_reason("What is this?", images=np.zeros((40, 48, 3), np.uint8))


def test_bad_image_type(model):
    with pytest.raises(ValueError, match="uint8"):
        model.fast_reason("What is this?", images=np.zeros((32, 32, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(3, H, W\)"):
        model.fast_reason("What is this?", images=torch.zeros(32, 32, 3))


def test_prompt_longer_than_the_context(model):
    long = "cube " * 600
    with pytest.raises(ValueError, match=r"longer than the context of 512 tokens"):
        model.fast_reason(long)
    with pytest.raises(ValueError, match=r"prompt \+ max_new_tokens .* longer than the context"):
        model.slow_reason("cube " * 480, max_new_tokens=64)


def test_placeholder_count_mismatch(model):
    img = np.zeros((32, 32, 3), np.uint8)
    with pytest.raises(ValueError, match=r"2 <image> placeholder\(s\) but 1 image"):
        model.fast_reason("<image> left, <image> right: which is red?", images=img)
    with pytest.raises(ValueError, match="3 image entries for 2 prompts"):
        model.fast_reason(["a", "b"], images=[img, img, img])


def test_bad_prompt_type(model):
    with pytest.raises(ValueError, match="a prompt must be"):
        model.fast_reason(42)
    with pytest.raises(ValueError, match="role"):
        model.slow_reason([{"role": "robot", "content": "hi"}])


def test_images_and_multi_turn_dialogue(model):
    img = np.zeros((32, 32, 3), np.uint8)
    conv = [
        {"role": "user", "content": "<image> What do you see?"},
        {"role": "assistant", "content": "A red cube."},
        {"role": "user", "content": "Where is it?"},
    ]
    r = model.slow_reason(conv, images=img, max_new_tokens=3)
    assert len(r.token_ids) == 1 and 1 <= len(r.token_ids[0]) <= 3
    # an image changes the answer's distribution: the image tokens are really used
    ids_a, lay, pv = model.encode("<image> What?", img)
    ids_b, _, pv2 = model.encode("<image> What?", np.full((32, 32, 3), 255, np.uint8))
    with torch.no_grad():
        la = model.generalist_logits(ids_a, lay, pv)
        lb = model.generalist_logits(ids_b, lay, pv2)
    assert not torch.allclose(la[:, -1], lb[:, -1])


def test_embedded_tokenizer_files_are_checked(tmp_path):
    from motvla.model.prompting import default_tokenizer_dir, verify_tokenizer_files

    d = default_tokenizer_dir()
    for f in d.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    verify_tokenizer_files(tmp_path)  # an intact copy passes
    other = tmp_path / "other"
    other.mkdir()
    for f in d.iterdir():
        (other / f.name).write_bytes(f.read_bytes())
    vocab = other / "vocab.json"
    vocab.write_bytes(vocab.read_bytes().replace(b'"hello"', b'"hellp"', 1))
    with pytest.raises(ValueError, match=r"tokenizer file .*vocab\.json has sha256"):
        verify_tokenizer_files(other)
    (other / "merges.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"lacks .*merges\.txt"):
        verify_tokenizer_files(other)
