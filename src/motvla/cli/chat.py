"""``motvla chat``: dialogue with the generalist (the paper's slow reasoning), multi-turn, with images, streamed."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from motvla.cli.commands import Preset, load_model, read_image
from motvla.core.errors import ConfigError, DataError
from motvla.core.names import DType


class Chat:
    """A multi-turn conversation with the generalist (the paper's dialogue mode): the messages and images so far,
    each answer streamed token by token, the conversation's length checked against the context before each turn."""

    def __init__(self, model, max_new_tokens: int = 128, do_sample: bool = False, temperature: float = 1.0,
                 top_p: float = 1.0, seed: int = 0) -> None:  # fmt: skip
        import torch

        self.model = model
        self.max_new_tokens = max_new_tokens
        self.sampling = {"do_sample": do_sample, "temperature": temperature, "top_p": top_p}
        self.generator = torch.Generator().manual_seed(seed)
        self.reset()

    def reset(self) -> None:
        self.messages: list[dict[str, str]] = []
        self.images: list[np.ndarray] = []

    def tokens(self) -> int:
        """The conversation's length in tokens (images included), as the model would see it now."""
        ids, _, _ = self.model.encode(self.messages, self.images or None)
        return int(ids.shape[1])

    def say(
        self, text: str, image: np.ndarray | None = None, stream: Callable[[str], None] | None = None
    ) -> str:
        """One user turn (``image``: an (S, S, 3) frame shown with it) -> the answer; ``stream`` gets the answer's
        text piece by piece as it is generated. A turn that would not fit the context is refused, and the
        conversation stays as it was."""
        from motvla.model.prompting import IMAGE_PLACEHOLDER

        self.messages.append(
            {"role": "user", "content": (IMAGE_PLACEHOLDER if image is not None else "") + text}
        )
        if image is not None:
            self.images.append(image)
        ids: list[int] = []
        shown = [""]

        def on_token(t: int) -> None:
            ids.append(t)
            now = self.model.tokenizer.decode(ids, skip_special_tokens=True)
            if stream is not None and len(now) > len(shown[0]) and not now.endswith("\ufffd"):
                stream(now[len(shown[0]) :])
                shown[0] = now

        try:
            out = self.model.slow_reason(self.messages, self.images or None, max_new_tokens=self.max_new_tokens,
                                         generator=self.generator, on_token=on_token, **self.sampling)  # fmt: skip
        except ValueError as e:
            self.messages.pop()
            if image is not None:
                self.images.pop()
            raise ConfigError(f"{e} The conversation so far is kept: /reset starts a new one.") from e
        answer = out.text[0]
        if stream is not None and len(answer) > len(shown[0]):
            stream(answer[len(shown[0]) :])
        self.messages.append({"role": "assistant", "content": answer})
        return answer


CHAT_HELP = (
    "/image PATH shows an image with the next message; /reset starts over; /tokens; /exit (or Ctrl-D) quits"
)


def chat(
    checkpoint: str | None = None,
    preset: Preset = "debug",
    image: str | None = None,
    max_new_tokens: int = 128,
    do_sample: bool = False,
    temperature: float = 1.0,
    top_p: float = 1.0,
    resize: bool = False,
    seed: int = 0,
    force: bool = False,
    device: str = "auto",
    dtype: DType = "auto",
) -> None:
    """Dialogue with the generalist (slow reasoning), multi-turn, with images, the answer streamed as it is generated.

    Commands inside the chat: /image PATH (shown with the next message), /reset, /tokens, /exit. A line that is
    not valid UTF-8 is skipped with a note, the conversation kept.

    Args:
        checkpoint: a MoTVLA.save_pretrained directory (an exported or converted model), a stage-1 checkpoint
            (runs/de_sft/checkpoints/last.ckpt), or a stage-2 checkpoint / exported policy (its backbone); default:
            a random ``preset`` (a smoke test).
        preset: the random-init preset when no checkpoint is given.
        image: an image shown with the first message.
        max_new_tokens: the longest answer.
        do_sample: sample each token (with ``temperature`` and ``top_p``) instead of greedy decoding.
        temperature: the sampling temperature, > 0 (1.0: the model's distribution); unused without ``do_sample``.
        top_p: nucleus sampling: sample from the most likely tokens whose probabilities sum to ``top_p`` (1.0: all
            tokens); unused without ``do_sample``.
        resize: resize images to the vision encoder's resolution (otherwise one of another size is refused).
        seed: the sampling seed.
        force: build a random preset even where there is too little memory for it (otherwise refused, with the
            numbers).
        device: where the model acts: auto (this process's GPU, else the CPU), cpu, cuda, cuda:N.
        dtype: what it computes in: auto (bf16 where the device has it natively, else fp32), fp32, bf16, fp16.
    """
    import contextlib
    import io
    import sys

    # a preset bigger than the memory is refused before it is built
    m = _chat_model(checkpoint, preset, force, device, dtype)
    size = m.config.vision.image_size if m.vision is not None else None
    session = Chat(m, max_new_tokens, do_sample, temperature, top_p, seed)
    pending = _load_chat_image(image, size, resize) if image else None
    print(
        f"[motvla chat] {checkpoint or 'preset ' + preset} on {where(m)}: context {m.config.max_position_embeddings} "
        f"tokens. {CHAT_HELP}"
    )
    # Bytes that are not UTF-8 come through as lone surrogates (that line is skipped), instead of a decoding error
    # that would end the chat and lose the conversation. Only possible before stdin is first read, and it cannot
    # be undone after (io.TextIOWrapper refuses both): stdin keeps it, which only the rest of this process sees.
    if getattr(sys.stdin, "errors", None) == "strict" and hasattr(sys.stdin, "reconfigure"):
        with contextlib.suppress(io.UnsupportedOperation):
            sys.stdin.reconfigure(errors="surrogateescape")
    _chat_loop(session, m, size, resize, pending)


NOT_UTF8 = "[that line is not valid UTF-8 (another terminal encoding?): skipped; the conversation is kept]"


def _chat_loop(session: Chat, m, size: int | None, resize: bool, pending: np.ndarray | None) -> None:
    while True:
        try:
            line = input("you> ")
        except EOFError:
            print()
            return
        except UnicodeDecodeError:  # stdin read before the chat began: the bad block is lost, not the chat
            print(NOT_UTF8)
            continue
        # surrogateescape's stand-ins for undecodable bytes
        if any("\udc80" <= ch <= "\udcff" for ch in line):
            print(NOT_UTF8)
            continue
        line = line.strip()
        if not line:
            continue
        if line in ("/exit", "/quit"):
            return
        if line == "/reset":
            session.reset()
            pending = None
            print("[new conversation]")
            continue
        if line == "/tokens":
            print(
                f"[{session.tokens() if session.messages else 0} tokens of {m.config.max_position_embeddings}]"
            )
            continue
        if line.startswith("/image"):
            try:
                pending = _load_chat_image(line[len("/image") :].strip(), size, resize)
                print("[image attached to the next message]")
            except (FileNotFoundError, ValueError) as e:
                print(f"[{e}]")
            continue
        print("motvla> ", end="", flush=True)
        try:
            session.say(line, pending, stream=lambda piece: print(piece, end="", flush=True))
            print()
        except ValueError as e:
            print(f"\n[{e}]")
        pending = None


def _load_chat_image(path: str, size: int | None, resize: bool) -> np.ndarray:
    if size is None:
        raise ConfigError("this model has no vision tower: it takes no images")
    img = read_image(path, size if resize else None)
    if img.shape[:2] != (size, size):
        raise DataError(f"{path} is {img.shape[1]}x{img.shape[0]}; the vision encoder takes {size}x{size}: pass "
                         "--resize true (or resize it yourself)")  # fmt: skip
    return img


def where(model) -> str:
    """``cpu float32``: the device and dtype of ``model``'s weights."""
    p = next(model.parameters())
    return f"{p.device} {str(p.dtype).removeprefix('torch.')}"


def _chat_model(
    model: str | None, preset: Preset, force: bool = False, device: str = "cpu", dtype: str = "fp32"
):
    """A model for dialogue: a model directory or stage-1 checkpoint, or a stage-2 policy's backbone, on
    ``device`` in ``dtype``."""

    if model and (Path(model) / "policy.json").is_file():
        from motvla.inference.policy import Policy

        backbone = Policy.from_checkpoint(model, device=device, dtype=dtype).backbone
        if backbone is None:
            raise ConfigError(
                f"{model} is a policy without a reasoning backbone (hde: none): it has no dialogue mode"
            )
        return backbone.eval()
    if model and model.endswith(".ckpt"):
        from motvla.inference.checkpoints import read_checkpoint

        stage = (read_checkpoint(model, weights=False).get("motvla") or {}).get("stage")
        if stage == "ae_dp":
            from motvla.inference.policy import Policy

            backbone = Policy.from_checkpoint(model, device=device, dtype=dtype).backbone
            if backbone is None:
                raise ConfigError(
                    f"{model} is a policy without a reasoning backbone (hde: none): no dialogue mode"
                )
            return backbone.eval()
    return load_model(model, preset, force, device, dtype).eval()
