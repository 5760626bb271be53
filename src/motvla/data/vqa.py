"""Stage-1 data: VQA shards -> tokenised, chat-templated batches with query targets and dialogue labels.

Batch (``collate_vqa``), axis legend ``B`` batch, ``T`` prompt tokens (left-padded), ``Q`` queries,
``N`` images in the batch::

    input_ids       (B, T) long     prompt (and, for slow samples, the answer) token ids
    segment, causal, valid, position_ids  (B, T)   the TokenLayout fields (positions as the prompt format
                                    lays them out: BAGEL's put a whole image at one position)
    pixel_values    (N, 3, S, S)    images in prompt order, or None
    query_targets   (B, Q) long     fast samples: answer tokens + EOS, then -100; slow rows all -100
    labels          (B, T) long     slow samples: answer tokens + EOS at their positions, else -100
    is_fast         (B,) bool
    state           (B, D_s) float32    raw robot state of robot samples (zeros elsewhere), or None
    has_state       (B,) bool           rows with a robot state, or None (both None unless ``state_dim > 0``)
    num_images      (B,) long       images of each sample (they are consecutive in pixel_values)
    scene           (B, D_c) float32    scene quantities of robot-scene samples (NaN elsewhere and where one
                                    does not apply: stage 0's auxiliary scene loss), or None if no row has them
    source, mode, key, prompt, answer   lists of str
"""

from __future__ import annotations

from typing import Any, Literal

import lightning as L
import numpy as np

from motvla.core.errors import ConfigError
from motvla.data.formats import BadSample, VQASample
from motvla.data.pipeline import (
    PAD_KEY,
    BadDataTracker,
    HeldOutShare,
    Loader,
    Mixture,
    Source,
    shard_pipeline,
    trainer_epoch,
)
from motvla.data.shards import load_manifest, shard_counts, shard_urls
from motvla.data.stats import manifest_dirs, merged_state_stats
from motvla.data.vqa_batch import (  # noqa: F401 - IGNORE, batch_layout, collate_vqa: the batch API
    IGNORE,
    Collate,
    auto_buckets,
    batch_layout,
    collate_vqa,
    unpack_batch,
)
from motvla.model.config import MoTVLAConfig, PromptFormat, compiles_attention
from motvla.model.prompting import IMAGE_PLACEHOLDER, EncodedPrompt, PromptEncoder, load_tokenizer
from motvla.model.vision import resize_image

_CACHE_SIZE = 4096
_DECODE_CHUNK = 64


class _Prompt:
    """A tokenised prompt as read-only numpy arrays (shared by every sample with the same prompt).

    int32, as the worker's half of a batch carries them (:func:`motvla.data.vqa_batch.pack_batch`)."""

    __slots__ = ("causal", "ids", "num_images", "position", "segment")

    def __init__(self, enc: EncodedPrompt) -> None:
        self.ids = np.asarray(enc.ids, dtype=np.int32)
        self.segment = np.asarray(enc.segment, dtype=np.int32)
        self.causal = np.asarray(enc.causal, dtype=bool)
        self.position = np.asarray(enc.position, dtype=np.int32)
        self.num_images = enc.num_images
        for a in (self.ids, self.segment, self.causal, self.position):
            a.flags.writeable = False


class VQAEncoder:
    """Raw webdataset sample -> training example (tokenised, images checked and resized, targets checked).

    An example holds the prompt's and the answer's token ids, not the padded rows: :func:`collate_vqa`
    lays a batch out in one go. Prompts and answers repeat (chat templates, robot task prompts, short
    answers), so their encodings are cached (up to ``_CACHE_SIZE`` distinct strings each); a sample's
    checks (placeholders against images, message roles, answer length, sequence length) run on every
    sample, cached or not.
    """

    def __init__(
        self,
        tokenizer,
        *,
        image_size: int,
        num_image_tokens: int,
        num_queries: int,
        max_tokens: int,
        resize_images: bool = True,
        state_dim: int = 0,
        prompt_format: str = "chatml",
        answer_mode: str = "sample",
    ) -> None:
        self.prompts = PromptEncoder(tokenizer, num_image_tokens, fmt=prompt_format)
        self.answer_mode = answer_mode
        self.state_dim = state_dim
        self.image_size = image_size
        self.num_queries = num_queries
        self.max_tokens = max_tokens
        self.resize_images = resize_images
        self._prompt_cache: dict[Any, _Prompt] = {}
        self._answer_cache: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
        self._no_targets = np.full(num_queries, IGNORE, dtype=np.int64)
        self._no_targets.flags.writeable = False

    def _images(self, images: list[np.ndarray]) -> np.ndarray | None:
        """(N, S, S, 3) uint8 at the encoder's resolution (resized when allowed); normalised per batch."""
        if not images:
            return None
        s = self.image_size
        if len(images) == 1 and images[0].shape[:2] == (s, s):
            return images[0][None]
        out = []
        for i, img in enumerate(images):
            if img.shape[:2] != (s, s):
                if not self.resize_images:
                    raise BadSample(
                        f"image {i} is {img.shape[1]}x{img.shape[0]}, expected {s}x{s} (resize_images=False)"
                    )
                img = resize_image(img, s)
            out.append(img)
        return np.stack(out)

    def _prompt(self, conv: list[dict[str, str]]) -> _Prompt:
        try:
            key: Any = (
                conv[0]["content"]
                if len(conv) == 1
                else tuple((m.get("role"), m.get("content")) for m in conv)
            )
            enc = self._prompt_cache.get(key)
        except TypeError:  # an unhashable message field: encode() says what is wrong with it
            key, enc = None, None
        if enc is None:
            try:
                enc = _Prompt(self.prompts.encode(conv))
            except ValueError as e:
                raise BadSample(str(e)) from e
            if key is not None and len(self._prompt_cache) < _CACHE_SIZE:
                self._prompt_cache[key] = enc
        return enc

    def _answer(self, answer: str) -> tuple[np.ndarray, np.ndarray | None]:
        """Answer token ids + EOS (``<|im_end|>``), and as query targets (``None`` if they do not fit)."""
        out = self._answer_cache.get(answer)
        if out is None:
            ids = np.asarray([*self.prompts.text_ids(answer), self.prompts.im_end], dtype=np.int32)
            targets = None
            if len(ids) <= self.num_queries:
                targets = self._no_targets.copy()
                targets[: len(ids)] = ids
                targets.flags.writeable = False
            ids.flags.writeable = False
            out = ids, targets
            if len(self._answer_cache) < _CACHE_SIZE:
                self._answer_cache[answer] = out
        return out

    def __call__(self, raw: dict[str, Any], answer_mode: str | None = None) -> dict[str, Any]:
        """``answer_mode``: this source's (:attr:`motvla.data.pipeline.Source.answer_mode`), else the encoder's."""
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
        enc = self._prompt([*(s.conversation or []), {"role": "user", "content": prompt}])
        answer, targets = self._answer(s.answer)
        Q = self.num_queries
        answer_mode = answer_mode or self.answer_mode
        mode = s.mode if answer_mode == "sample" else answer_mode
        if mode == "fast":
            if targets is None:
                raise BadSample(
                    f"fast-mode answer is {len(answer)} tokens with EOS, more than the {Q} queries decode; "
                    "filter it when writing the shards (max_answer_tokens) or raise num_queries"
                )
            total = len(enc.ids) + Q
        else:
            targets = self._no_targets
            total = len(enc.ids) + len(answer)
        if total > self.max_tokens:
            raise BadSample(
                f"sequence is {total} tokens (prompt, images and targets), over max_tokens={self.max_tokens}"
            )
        state = None
        if self.state_dim and s.state is not None:
            if s.state.shape != (self.state_dim,):
                raise BadSample(
                    f"the robot state has {s.state.shape[0]} values but state_dim={self.state_dim} (the model's "
                    "state token); set data.state_dim and model.model_overrides.state_dim to the data's width"
                )
            state = s.state
        return {
            "state": state,
            "scene": s.scene,
            "enc": enc,
            "answer_ids": answer,
            "query_targets": targets,
            "pixel_values": self._images(s.images),
            "source": s.source,
            "mode": mode,
            "key": s.key,
            "prompt": s.prompt,
            "answer": s.answer,
        }


STANDALONE = {
    "image_size": 32,
    "num_image_tokens": 16,
    "num_queries": 16,
    "state_dim": 0,
    "prompt_format": "chatml",
}
"""The model settings of a data module used without a model (the debug preset's)."""


def pad_example(example: dict[str, Any]) -> dict[str, Any]:
    """A held-out padding item (:class:`motvla.data.pipeline.HeldOutShare`): ``example``'s shapes, no targets,
    mode ``pad`` (no record, no prediction)."""
    return {
        **example,
        "key": PAD_KEY,
        "mode": "pad",
        "query_targets": np.full_like(example["query_targets"], IGNORE),
    }


class _SourceDecode:
    """An encoder whose examples carry the source's configured name (e.g. to tell val from val_alt) and its answer
    mode."""

    def __init__(self, encoder: VQAEncoder, name: str | None, answer_mode: str | None) -> None:
        self.encoder = encoder
        self.name = name
        self.answer_mode = answer_mode

    def __call__(self, raw: dict[str, Any]) -> dict[str, Any]:
        out = self.encoder(raw, self.answer_mode)
        if self.name is not None:
            out["source"] = self.name
        return out


class VQADataModule(L.LightningDataModule):
    """VQA shards (one or more weighted sources) for stage 1."""

    def __init__(
        self,
        train: list[Source],
        val: list[Source] | None = None,
        image_size: int | None = None,
        num_image_tokens: int | None = None,
        num_queries: int | None = None,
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
        state_dim: int | None = None,
        prompt_format: PromptFormat | None = None,
        answer_mode: Literal["sample", "slow"] = "sample",
        length_buckets: list[int] | Literal["auto"] | None = "auto",
    ) -> None:
        """
        Args:
            train: weighted sources (shard directory, glob or brace pattern each).
            val: held-out sources, read once each, in order, per validation run.
            image_size: vision encoder resolution; other sizes are resized when ``resize_images``.
            num_image_tokens: image tokens per image (``(image_size // patch_size) ** 2`` of the model).
            num_queries: learnable queries of the model (fast-mode answers must fit, with EOS).

                These three, ``state_dim`` and ``prompt_format`` belong to the model: left unset (None), stage 1
                takes them from it (:meth:`use_backbone`), so model and data cannot disagree; set, they must
                equal the model's. Without a model they default to the debug preset's (32, 16, 16, 0, chatml).
            max_tokens: longest sequence (prompt + images + targets); longer samples are bad samples.
            tokenizer_dir: local directory of the model base's tokenizer (e.g. its Qwen2.5 or BAGEL directory);
                default: the embedded Qwen2 tokenizer (the presets'). Stage 1 refuses one that tokenises otherwise.
            batch_size: training samples per batch, per process.
            val_batch_size: held-out samples per batch, per process (default: ``batch_size``).
            num_workers: dataloader worker processes per process (0: load in the main process).
            shuffle_buffer: training samples held in each source's shuffle buffer (0: no shuffling); held-out
                sources are read in order.
            samples_per_epoch: training samples per rank and epoch (rounded to whole batches per worker);
                ``None`` reads each shard once per epoch (needs ``resample: false``).
            resample: draw training shards with replacement (webdataset's recommended DDP mode).
            resize_images: resize images of another size to ``image_size`` (PIL bicubic); false makes them bad
                samples.
            max_bad_fraction: stop with an error once this fraction of samples seen is bad.
            seed: seed of the shard draws, shuffles and source mixture (offset per source and training process).
            state_dim: width of the robot state of robot samples, passed to the model's state token (the
                model's ``state_dim``); 0 leaves the states out of the batches.
            prompt_format: how prompts become tokens (``MoTVLAConfig.prompt_format``): the model's, which
                belongs to its base (``bagel`` for a BAGEL base, ``chat_template`` for an HF Qwen2.5
                directory, ``chatml`` for presets); stage 1 refuses a mismatch.
            answer_mode: ``sample``: each sample's own mode (``fast``: decoded by the queries, ``slow``: dialogue);
                ``slow``: every answer as generalist dialogue, next-token targets (stage 0).
            length_buckets: pad each batch to the first of these lengths that holds its longest row, so that a
                compiled attention kernel meets a few lengths, not one per batch; ``auto``: powers of two from 64 to
                ``max_tokens`` where the model compiles its attention (flex on a GPU, or ``compile_attention``),
                else none; ``null``: none (each batch padded to its longest row).
        """
        super().__init__()
        self.save_hyperparameters()
        if samples_per_epoch is None and resample:
            raise ConfigError("samples_per_epoch=None (one pass over the shards) needs resample=False")
        if isinstance(length_buckets, list) and not all(
            isinstance(e, int) and e >= 1 for e in length_buckets
        ):
            raise ConfigError(
                f"length_buckets must be lengths >= 1 (tokens), 'auto' or null; got {length_buckets}"
            )
        self.train_sources = list(train)
        self.val_sources = list(val or [])
        self.tokenizer = None
        self.model_settings: dict[str, Any] | None = None

    def setup(self, stage: str | None = None) -> None:
        if self.tokenizer is None:
            self.tokenizer = load_tokenizer(self.hparams.tokenizer_dir)
        if self.model_settings is None:
            self.model_settings = {
                k: d if self.hparams[k] is None else self.hparams[k] for k, d in STANDALONE.items()
            }
        self._build_encoder()

    def use_backbone(self, config: MoTVLAConfig) -> None:
        """Takes the settings that belong to the model (``MODEL_SETTINGS``) from ``config``; raises if one was set
        to something else here. Stage 1 calls it once the model is built, before any batch is read."""
        vision = config.vision
        theirs = {
            "image_size": vision.image_size if vision is not None else STANDALONE["image_size"],
            "num_image_tokens": vision.num_image_tokens if vision is not None else 0,
            "num_queries": config.num_queries,
            "state_dim": config.state_dim,
            "prompt_format": config.prompt_format,
        }
        for k, v in theirs.items():
            mine = self.hparams[k]
            if mine is not None and mine != v:
                raise ConfigError(
                    f"the model's {k} is {v!r} but data.{k}={mine!r}; leave data.{k} unset (the data module takes "
                    f"it from the model) or set it to {v!r}."
                )
        self.model_settings = theirs
        self.compiled_attention = compiles_attention(config, self._device_type())
        if self.tokenizer is not None:
            self._build_encoder()

    def _build_encoder(self) -> None:
        ms = self.model_settings
        self.encoder = VQAEncoder(
            self.tokenizer,
            image_size=ms["image_size"],
            num_image_tokens=ms["num_image_tokens"],
            num_queries=ms["num_queries"],
            max_tokens=self.hparams.max_tokens,
            resize_images=self.hparams.resize_images,
            state_dim=ms["state_dim"],
            prompt_format=ms["prompt_format"],
            answer_mode=self.hparams.answer_mode,
        )

    def motion_step_sources(self, held_out: bool = True) -> list[str]:
        """The training (and, with ``held_out``, held-out) sources that hold robot motion-step labels (robot VQA made
        from demonstration episodes: their manifests name the ``episodes``): the domain expert's targets, which stage
        0 never trains on."""
        found = []
        for src in [*self.train_sources, *(self.val_sources if held_out else [])]:
            if any("episodes" in load_manifest(d) for d in manifest_dirs(src.shards)):
                found.append(str(src.shards))
        return found

    def state_stats(self) -> dict[str, list[float]] | None:
        """Per-dimension min / max of the robot state over the training sources that record them (robot VQA
        manifests carry their episodes' ``state_stats``), merged; None if none does
        (:func:`motvla.data.stats.merged_state_stats`)."""
        return merged_state_stats([d for src in self.train_sources for d in manifest_dirs(src.shards)])

    def buckets(self) -> list[int] | None:
        """The batches' padded lengths (``length_buckets`` resolved), or None: each batch its longest row."""
        b = self.hparams.length_buckets
        if b == "auto":
            return (
                auto_buckets(self.hparams.max_tokens) if getattr(self, "compiled_attention", False) else None
            )
        return sorted(b) if b else None

    def _device_type(self) -> str:
        t = getattr(self, "trainer", None)
        return t.strategy.root_device.type if t is not None else "cpu"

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
            plain = src.name is None and src.answer_mode is None
            decode = self.encoder if plain else _SourceDecode(self.encoder, src.name, src.answer_mode)
            pipes.append(
                shard_pipeline(
                    shard_urls(src.shards),
                    tracker=tracker,
                    expected=shard_counts(src.shards),
                    decode=decode,
                    resample=hp.resample and train,
                    shuffle_buffer=hp.shuffle_buffer if train else 0,
                    seed=hp.seed + 1000 * i + (rank if hp.resample and train else 0),
                    decode_chunk=_DECODE_CHUNK,
                    held_out=None if train else HeldOutShare(rank, world, pad_example),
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
            collate_fn=Collate(self.encoder.prompts.pad_id, self.buckets()),
            finalize=unpack_batch,
            epoch=trainer_epoch(self),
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

    def test_dataloader(self) -> Loader:
        """The held-out sources (``val``), read once (``motvla test``)."""
        return self._held_out("test")

    def predict_dataloader(self) -> Loader:
        """The held-out sources (``val``), read once (``motvla predict``)."""
        return self._held_out("predict")

    def _held_out(self, what: str) -> Loader:
        if not self.val_sources:
            raise ConfigError(
                f"`motvla {what}` reads the held-out sources, but data.val is empty; set data.val."
            )
        return self.val_dataloader()
