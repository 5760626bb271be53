"""Stage-1 data: VQA shards -> tokenised, chat-templated batches with query targets and dialogue labels.

Batch (``collate_vqa``), axis legend ``B`` batch, ``T`` prompt tokens (left-padded), ``Q`` queries,
``N`` images in the batch::

    input_ids       (B, T) long     prompt (and, for slow samples, the answer) token ids
    segment, causal, valid, position_ids  (B, T)   the TokenLayout fields
    pixel_values    (N, 3, S, S)    images in prompt order, or None
    query_targets   (B, Q) long     fast samples: answer tokens + EOS, then -100; slow rows all -100
    labels          (B, T) long     slow samples: answer tokens + EOS at their positions, else -100
    is_fast         (B,) bool
    num_images      (B,) long       images of each sample (they are consecutive in pixel_values)
    source, mode, key, prompt, answer   lists of str
"""

from __future__ import annotations

from typing import Any

import lightning as L
import numpy as np

from motvla.data.formats import BadSample, VQASample
from motvla.data.pipeline import BadDataTracker, Loader, Mixture, Source, shard_pipeline
from motvla.data.shards import shard_counts, shard_urls
from motvla.model.masks import TokenLayout
from motvla.model.prompting import IMAGE_PLACEHOLDER, EncodedPrompt, PromptEncoder, collate, load_tokenizer
from motvla.model.vision import normalize_uint8

IGNORE = -100


class VQAEncoder:
    """Raw webdataset sample -> training example (tokenised, images preprocessed, targets built)."""

    def __init__(
        self,
        tokenizer,
        *,
        image_size: int,
        num_image_tokens: int,
        num_queries: int,
        max_tokens: int,
        resize_images: bool = True,
    ) -> None:
        self.prompts = PromptEncoder(tokenizer, num_image_tokens)
        self.image_size = image_size
        self.num_queries = num_queries
        self.max_tokens = max_tokens
        self.resize_images = resize_images

    def _images(self, images: list[np.ndarray]) -> np.ndarray | None:
        """(N, S, S, 3) uint8 at the encoder's resolution (resized when allowed); normalised per batch."""
        if not images:
            return None
        s = self.image_size
        out = []
        for i, img in enumerate(images):
            if img.shape[:2] != (s, s):
                if not self.resize_images:
                    raise BadSample(
                        f"image {i} is {img.shape[1]}x{img.shape[0]}, expected {s}x{s} (resize_images=False)"
                    )
                from PIL import Image

                img = np.asarray(Image.fromarray(img).resize((s, s), Image.BICUBIC))
            out.append(img)
        return np.stack(out)

    def __call__(self, raw: dict[str, Any]) -> dict[str, Any]:
        s = VQASample.from_wds(raw)
        prompt = s.prompt
        n_ph = prompt.count(IMAGE_PLACEHOLDER) + sum(
            m.get("content", "").count(IMAGE_PLACEHOLDER) for m in (s.conversation or [])
        )
        if n_ph == 0 and s.images:
            prompt = IMAGE_PLACEHOLDER * len(s.images) + prompt
            n_ph = len(s.images)
        if n_ph != len(s.images):
            raise BadSample(f"{n_ph} {IMAGE_PLACEHOLDER} placeholder(s) but {len(s.images)} image(s)")
        conv = [*(s.conversation or []), {"role": "user", "content": prompt}]
        try:
            enc = self.prompts.encode(conv)
        except ValueError as e:
            raise BadSample(str(e)) from e
        answer = [*self.prompts.text_ids(s.answer), self.prompts.im_end]
        Q = self.num_queries
        if s.mode == "fast":
            if len(answer) > Q:
                raise BadSample(
                    f"fast-mode answer is {len(answer)} tokens with EOS, more than the {Q} queries decode; "
                    "filter it when writing the shards (max_answer_tokens) or raise num_queries"
                )
            targets = answer + [IGNORE] * (Q - len(answer))
            labels = None
            total = len(enc.ids) + Q
        else:
            targets = [IGNORE] * Q
            n_prompt = len(enc.ids)
            last = enc.segment[-1]
            enc = EncodedPrompt(
                enc.ids + answer,
                enc.segment + [last] * len(answer),
                enc.causal + [True] * len(answer),
                enc.num_images,
            )
            labels = [IGNORE] * n_prompt + answer
            total = len(enc.ids)
        if total > self.max_tokens:
            raise BadSample(
                f"sequence is {total} tokens (prompt, images and targets), over max_tokens={self.max_tokens}"
            )
        return {
            "enc": enc,
            "labels": labels,
            "query_targets": targets,
            "pixel_values": self._images(s.images),
            "source": s.source,
            "mode": s.mode,
            "key": s.key,
            "prompt": s.prompt,
            "answer": s.answer,
        }


def collate_vqa(samples: list[dict[str, Any]], pad_id: int) -> dict[str, Any]:
    """Collates examples into a batch of numpy arrays (``Loader`` turns them into tensors)."""
    input_ids, layout = collate([s["enc"] for s in samples], pad_id)
    B, T = input_ids.shape
    labels = np.full((B, T), IGNORE, dtype=np.int64)
    for b, s in enumerate(samples):
        if s["labels"] is not None:
            n = len(s["labels"])
            labels[b, T - n :] = s["labels"]
    pix = [s["pixel_values"] for s in samples if s["pixel_values"] is not None]
    return {
        "input_ids": input_ids.numpy(),
        "segment": layout.segment.numpy(),
        "causal": layout.causal.numpy(),
        "valid": layout.valid.numpy(),
        "position_ids": layout.position_ids.numpy(),
        "pixel_values": normalize_uint8(np.concatenate(pix)) if pix else None,
        "query_targets": np.asarray([s["query_targets"] for s in samples], dtype=np.int64),
        "labels": labels,
        "is_fast": np.asarray([s["mode"] == "fast" for s in samples]),
        "num_images": np.asarray(
            [0 if s["pixel_values"] is None else len(s["pixel_values"]) for s in samples]
        ),
        **{k: [s[k] for s in samples] for k in ("source", "mode", "key", "prompt", "answer")},
    }


def batch_layout(batch: dict[str, Any]) -> TokenLayout:
    """The TokenLayout of a collated batch (kept as flat tensors so Lightning moves them to the device)."""
    return TokenLayout(batch["segment"], batch["causal"], batch["valid"], batch["position_ids"])


class _Renamed:
    """An encoder whose examples carry the source's configured name (e.g. to tell val from val_alt)."""

    def __init__(self, encoder: VQAEncoder, name: str) -> None:
        self.encoder = encoder
        self.name = name

    def __call__(self, raw: dict[str, Any]) -> dict[str, Any]:
        out = self.encoder(raw)
        out["source"] = self.name
        return out


class _Collate:
    def __init__(self, pad_id: int) -> None:
        self.pad_id = pad_id

    def __call__(self, samples):
        return collate_vqa(samples, self.pad_id)


class VQADataModule(L.LightningDataModule):
    """VQA shards (one or more weighted sources) for stage 1."""

    def __init__(
        self,
        train: list[Source],
        val: list[Source] | None = None,
        image_size: int = 32,
        num_image_tokens: int = 16,
        num_queries: int = 16,
        max_tokens: int = 512,
        tokenizer_dir: str | None = None,
        batch_size: int = 8,
        val_batch_size: int | None = None,
        num_workers: int = 2,
        shuffle_buffer: int = 1000,
        samples_per_epoch: int | None = 2048,
        resample: bool = True,
        resize_images: bool = True,
        max_bad_fraction: float = 0.01,
        seed: int = 0,
    ) -> None:
        """
        Args:
            train: weighted sources (shard directory, glob or brace pattern each).
            val: held-out sources, read once each, in order, per validation run.
            image_size: vision encoder resolution; other sizes are resized when ``resize_images``.
            num_image_tokens: image tokens per image (``(image_size // patch_size) ** 2`` of the model).
            num_queries: learnable queries of the model (fast-mode answers must fit, with EOS).
            max_tokens: longest sequence (prompt + images + targets); longer samples are bad samples.
            samples_per_epoch: training samples per rank and epoch (rounded to whole batches per worker);
                ``None`` reads each shard once per epoch (needs ``resample: false``).
            resample: draw training shards with replacement (webdataset's recommended DDP mode).
            max_bad_fraction: stop with an error once this fraction of samples seen is bad.
        """
        super().__init__()
        self.save_hyperparameters()
        if samples_per_epoch is None and resample:
            raise ValueError("samples_per_epoch=None (one pass over the shards) needs resample=False")
        self.train_sources = list(train)
        self.val_sources = list(val or [])
        self.tokenizer = None

    def setup(self, stage: str | None = None) -> None:
        if self.tokenizer is None:
            self.tokenizer = load_tokenizer(self.hparams.tokenizer_dir)
        hp = self.hparams
        self.encoder = VQAEncoder(
            self.tokenizer,
            image_size=hp.image_size,
            num_image_tokens=hp.num_image_tokens,
            num_queries=hp.num_queries,
            max_tokens=hp.max_tokens,
            resize_images=hp.resize_images,
        )

    def _rank(self) -> tuple[int, int]:
        t = getattr(self, "trainer", None)
        return (t.global_rank, t.world_size) if t is not None else (0, 1)

    def _samples_per_epoch(self) -> int | None:
        n = self.hparams.samples_per_epoch
        if n is None:
            return None
        unit = self.hparams.batch_size * max(1, self.hparams.num_workers)
        rounded = max(unit, n // unit * unit)
        if rounded != n:
            import warnings

            warnings.warn(
                f"samples_per_epoch={n} rounded to {rounded} (a whole number of batches of {self.hparams.batch_size} "
                f"for each of {max(1, self.hparams.num_workers)} worker(s))",
                stacklevel=2,
            )
        return rounded

    def _dataset(self, sources: list[Source], train: bool) -> Mixture:
        hp = self.hparams
        rank, world = self._rank()
        pipes = []
        for i, src in enumerate(sources):
            tracker = BadDataTracker(hp.max_bad_fraction, name=src.name or str(src.shards))
            decode = self.encoder if src.name is None else _Renamed(self.encoder, src.name)
            pipes.append(
                shard_pipeline(
                    shard_urls(src.shards),
                    tracker=tracker,
                    expected=shard_counts(src.shards),
                    decode=decode,
                    resample=hp.resample and train,
                    shuffle_buffer=hp.shuffle_buffer if train else 0,
                    seed=hp.seed + 1000 * i + (rank if hp.resample and train else 0),
                )
            )
        return Mixture(
            pipes,
            [s.weight for s in sources],
            self._samples_per_epoch() if train else None,
            seed=hp.seed,
            world_size=world,
            rank=rank,
        )

    def _loader(self, dataset, batch_size: int) -> Loader:
        nw = self.hparams.num_workers
        return Loader(
            dataset,
            batch_size=batch_size,
            num_workers=nw,
            collate_fn=_Collate(self.encoder.prompts.pad_id),
            persistent_workers=False,
            prefetch_factor=4 if nw else None,
        )

    def train_dataloader(self) -> Loader:
        return self._loader(self._dataset(self.train_sources, train=True), self.hparams.batch_size)

    def val_dataloader(self) -> Loader | list:
        if not self.val_sources:
            return []
        return self._loader(
            self._dataset(self.val_sources, train=False),
            self.hparams.val_batch_size or self.hparams.batch_size,
        )
