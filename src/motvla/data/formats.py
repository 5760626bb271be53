"""The shard formats (version 1): VQA samples and episode samples, as webdataset tar members.

See ``docs/data_format.md`` for the full specification. In short, every sample is a group of tar
members sharing a key:

VQA sample (stage 1)::

    <key>.json       {"format": "motvla.vqa", "version": 1, "prompt", "answer", "source",
                      "mode": "fast"|"slow", "num_images", "conversation"?: [{"role", "content"}, ...]}
    <key>.img0.png   image 0 (RGB, uint8), <key>.img1.png, ...
    <key>.state.npy  optional (D_s,) float32, the robot state at the frame (robot samples; the state token)
    <key>.scene.npy  optional (D_c,) float32, the frame's scene quantities from privileged state (robot-scene
                     samples; stage 0's auxiliary scene loss), NaN where one does not apply

Episode sample (stage 2)::

    <key>.json         {"format": "motvla.episode", "version": 1, "env_id", "control_mode", "seed",
                        "success", "task_prompts": [...], "step_texts": [...], "num_frames"}
    <key>.rgb.npy      (T, H, W, 3) uint8, per-frame camera images
    <key>.state.npy    (T, D_s) float32, robot state (+ privileged object poses in that variant)
    <key>.actions.npy  (T, D_a) float32, the action taken at each frame
    <key>.step.npy     (T,) int64, index into step_texts of the motion step at each frame
    <key>.privileged.npy optional (T, D_p) float32, full simulator state (object poses: the quick-validation variant)
    <key>.extra.npy    optional (T, D_e) float32, what ManiSkill's image observation modes give beside the frames
                       (``extra``: e.g. PickCube's goal position, hidden from the cameras)
    <key>.hde.npy      optional (T, Q, D) float16, cached domain-expert hidden states per frame (the first task
                       prompt), or (P, T, Q, D): one per task prompt paraphrase, in task_prompts order
    <key>.hde_mask.npy optional (T, Q) bool, or (P, T, Q) with a (P, T, Q, D) hde
"""

from __future__ import annotations

import io
import json
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from motvla.core.errors import DataError

FORMAT_VERSION = 1
VQA_FORMAT = "motvla.vqa"
EPISODE_FORMAT = "motvla.episode"
Mode = Literal["fast", "slow"]


class BadSample(DataError):
    """A sample that cannot be used; the message says what is wrong with it."""


def encode_png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_FAST_PNG_MAX_PIXELS = 1 << 20


def decode_small_rgb_png(data: bytes) -> np.ndarray | None:
    """The pixels of a small 8-bit RGB PNG (what :func:`encode_png` writes), or ``None`` to leave it to PIL.

    ``Image.open`` + ``np.asarray`` spend ~30 us of Python per image on format probing and chunk
    bookkeeping, most of the decode time of a 32 px scene. This reads the chunks itself and runs
    PIL's own PNG pixel decoder (the "zip" decoder ``Image.open`` uses) and raw encoder directly, so
    the pixels are PIL's, in ~12 us. It takes only the plain layout (signature, IHDR, IDAT..., IEND and
    nothing after it; 8-bit RGB, not interlaced, every chunk's CRC right, at most
    ``_FAST_PNG_MAX_PIXELS``); anything else, valid or broken, gives ``None``, and ``Image.open``
    decodes it (or rejects it, with its message) as before.
    """
    if not data.startswith(_PNG_SIGNATURE):
        return None
    from PIL import Image

    n = len(data)
    pos = 8
    size = None
    idat: list[bytes] = []
    while True:
        if pos + 12 > n:
            return None
        length, ctype = struct.unpack_from(">I4s", data, pos)
        end = pos + 8 + length
        if end + 4 > n or zlib.crc32(data[pos + 4 : end]) != struct.unpack_from(">I", data, end)[0]:
            return None
        if size is None:
            if ctype != b"IHDR" or length != 13:
                return None
            w, h, depth, color, compression, filtering, interlace = struct.unpack_from(
                ">IIBBBBB", data, pos + 8
            )
            if (depth, color, compression, filtering, interlace) != (8, 2, 0, 0, 0):
                return None
            if not 0 < w * h <= _FAST_PNG_MAX_PIXELS:
                return None
            size = (w, h)
        elif ctype == b"IDAT":
            idat.append(data[pos + 8 : end])
        elif ctype == b"IEND":
            if length or end + 4 != n or not idat:
                return None
            break
        else:
            return None
        pos = end + 4
    try:
        im = Image.core.new("RGB", size)
        decoder = Image.core.zip_decoder("RGB", "RGB")
        decoder.setimage(im)
        consumed, err = decoder.decode(b"".join(idat))
        if consumed >= 0 or err != 0:  # not enough data, or a zlib / filter error
            return None
        encoder = Image.core.raw_encoder("RGB", "RGB")
        encoder.setimage(im)
        _, status, pixels = encoder.encode(w * h * 3)
    except Exception:
        return None
    if status != 1 or len(pixels) != w * h * 3:
        return None
    return np.frombuffer(pixels, np.uint8).reshape(h, w, 3)


def decode_png(data: bytes, what: str) -> np.ndarray:
    from PIL import Image

    img = decode_small_rgb_png(data)
    if img is not None:
        return img
    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im if im.mode == "RGB" else im.convert("RGB"))
    except Exception as e:
        raise BadSample(f"{what} is not a decodable image ({type(e).__name__}: {e})") from e


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def _unnpy(data: bytes, what: str) -> np.ndarray:
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:
        raise BadSample(f"{what} is not a valid .npy array ({type(e).__name__}: {e})") from e


def _meta(sample: dict[str, Any], fmt: str) -> dict[str, Any]:
    if "json" not in sample:
        raise BadSample(
            f"missing the 'json' member (has {sorted(k for k in sample if not k.startswith('__'))})"
        )
    try:
        meta = json.loads(sample["json"])
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BadSample(f"the 'json' member is not valid JSON ({e})") from e
    if meta.get("format") != fmt:
        raise BadSample(f"format is {meta.get('format')!r}, expected {fmt!r}")
    if meta.get("version") != FORMAT_VERSION:
        raise BadSample(f"format version {meta.get('version')!r}, this motvla reads version {FORMAT_VERSION}")
    return meta


def _require(meta: dict, keys: dict[str, type | tuple[type, ...]]) -> None:
    for k, t in keys.items():
        if k not in meta:
            raise BadSample(f"json lacks the key {k!r}")
        if not isinstance(meta[k], t):
            raise BadSample(f"json key {k!r} is {type(meta[k]).__name__}, expected {t}")


@dataclass
class VQASample:
    """One question-answer pair with its images."""

    key: str
    prompt: str
    answer: str
    source: str
    mode: Mode
    images: list[np.ndarray] = field(default_factory=list)
    """(H, W, 3) uint8 each."""
    conversation: list[dict[str, str]] | None = None
    """Earlier turns (multi-turn dialogue), before ``prompt``."""
    state: np.ndarray | None = None
    """(D_s,) float32 robot state of the frame (robot samples), read by the fast-reasoning state token."""
    scene: np.ndarray | None = None
    """(D_c,) float32 scene quantities of the frame written from the simulator's privileged state (robot-scene
    samples: :func:`motvla.data.scenes.scene_vector`), NaN where one does not apply (a second cube the task lacks);
    the target of stage 0's auxiliary scene loss."""

    def __post_init__(self) -> None:
        if self.state is not None:
            self.state = _check_state(np.asarray(self.state), "state")
        if self.scene is not None:
            self.scene = _check_scene(np.asarray(self.scene))

    def to_wds(self) -> dict[str, Any]:
        meta = {
            "format": VQA_FORMAT,
            "version": FORMAT_VERSION,
            "prompt": self.prompt,
            "answer": self.answer,
            "source": self.source,
            "mode": self.mode,
            "num_images": len(self.images),
        }
        if self.conversation:
            meta["conversation"] = self.conversation
        out: dict[str, Any] = {"__key__": self.key, "json": json.dumps(meta).encode()}
        for i, img in enumerate(self.images):
            out[f"img{i}.png"] = encode_png(img)
        if self.state is not None:
            out["state.npy"] = _npy(self.state)
        if self.scene is not None:
            out["scene.npy"] = _npy(self.scene)
        return out

    @classmethod
    def from_wds(cls, sample: dict[str, Any]) -> VQASample:
        meta = _meta(sample, VQA_FORMAT)
        _require(meta, {"prompt": str, "answer": str, "source": str, "mode": str, "num_images": int})
        if meta["mode"] not in ("fast", "slow"):
            raise BadSample(f"mode is {meta['mode']!r}, expected 'fast' or 'slow'")
        images = []
        for i in range(meta["num_images"]):
            k = f"img{i}.png"
            if k not in sample:
                raise BadSample(f"json says {meta['num_images']} image(s) but member {k!r} is missing")
            images.append(decode_png(sample[k], k))
        state = _unnpy(sample["state.npy"], "state.npy") if "state.npy" in sample else None
        scene = _unnpy(sample["scene.npy"], "scene.npy") if "scene.npy" in sample else None
        return cls(
            key=sample.get("__key__", "?"),
            prompt=meta["prompt"],
            answer=meta["answer"],
            source=meta["source"],
            mode=meta["mode"],
            images=images,
            conversation=meta.get("conversation"),
            state=state,
            scene=scene,
        )


def _check_scene(x: np.ndarray) -> np.ndarray:
    if x.ndim != 1 or not np.issubdtype(x.dtype, np.floating):
        raise BadSample(f"scene must be a 1-D float array (the scene quantities), got {x.shape} {x.dtype}")
    if np.isinf(x).any() or np.isnan(x).all():
        raise BadSample(
            "scene holds inf values or nothing but NaN (NaN marks only a quantity that does not apply)"
        )
    return x.astype(np.float32, copy=False)


def _check_state(x: np.ndarray, what: str) -> np.ndarray:
    if x.ndim != 1 or not np.issubdtype(x.dtype, np.floating):
        raise BadSample(f"{what} must be a 1-D float array (the robot state), got {x.shape} {x.dtype}")
    if not np.isfinite(x).all():
        raise BadSample(f"{what} holds NaN or inf values")
    return x.astype(np.float32, copy=False)


def _check_finite(a: np.ndarray | None, name: str, key: str) -> None:
    """Refuses NaN / inf in an episode's float array: one such value makes every window over that frame (and
    the normalisation statistics of the whole set) NaN, and training on it writes NaN into the weights."""
    if a is None or not np.issubdtype(a.dtype, np.floating):
        return
    bad = ~np.isfinite(a)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise BadSample(
            f"{name} of episode {key!r} holds {int(bad.sum())} non-finite value(s) (the first, {a[first]}, at "
            f"{name}[{', '.join(map(str, first))}], frame {first[0]}); regenerate or drop this episode."
        )


@dataclass
class Episode:
    """One demonstration: per-frame observations, actions and motion-step labels."""

    key: str
    rgb: np.ndarray
    """(T, H, W, 3) uint8."""
    state: np.ndarray
    """(T, D_s) float32."""
    actions: np.ndarray
    """(T, D_a) float32."""
    step: np.ndarray
    """(T,) int64 index into ``step_texts``."""
    step_texts: list[str]
    task_prompts: list[str]
    env_id: str
    control_mode: str
    seed: int
    success: bool
    privileged: np.ndarray | None = None
    """(T, D_p) float32 full simulator state (robot + object poses), optional."""
    extra: np.ndarray | None = None
    """(T, D_e) float32 ManiSkill's image-mode ``extra`` observation (:func:`motvla.sim.demos.image_obs_extra`),
    optional: what a visual policy is given beside the frames and the robot state (PickCube's goal position)."""
    hde: np.ndarray | None = None
    """(T, Q, D) float16 cached h^DE with the first task prompt, or (P, T, Q, D) with each of the P task prompts
    (``motvla data cache-features --prompts all``), optional."""
    hde_mask: np.ndarray | None = None
    """(T, Q) bool, or (P, T, Q), with ``hde``."""

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        T = len(self.rgb)
        if self.rgb.ndim != 4 or self.rgb.shape[-1] != 3 or self.rgb.dtype != np.uint8:
            raise BadSample(f"rgb must be (T, H, W, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}")
        for name in ("state", "actions"):
            a = getattr(self, name)
            if a.ndim != 2 or len(a) != T:
                raise BadSample(f"{name} must be (T={T}, D), got {a.shape}")
        if self.step.shape != (T,):
            raise BadSample(f"step must be (T={T},), got {self.step.shape}")
        if T == 0:
            raise BadSample("episode has no frames")
        if self.step.min() < 0 or self.step.max() >= len(self.step_texts):
            raise BadSample(
                f"step indices span [{self.step.min()}, {self.step.max()}] but there are {len(self.step_texts)} step texts"
            )
        if not self.task_prompts:
            raise BadSample("episode has no task prompt")
        for name in ("privileged", "extra"):
            a = getattr(self, name)
            if a is not None and (a.ndim != 2 or len(a) != T):
                raise BadSample(f"{name} must be (T={T}, D), got {a.shape}")
        if (self.hde is None) != (self.hde_mask is None):
            raise BadSample("hde and hde_mask come together")
        if self.hde is not None:
            per_prompt = self.hde.ndim == 4
            lead = (len(self.task_prompts), T) if per_prompt else (T,)
            if (
                self.hde.ndim not in (3, 4)
                or self.hde.shape[: len(lead)] != lead
                or self.hde_mask.shape != self.hde.shape[:-1]
            ):
                raise BadSample(
                    f"hde must be (T={T}, Q, D) with hde_mask (T, Q), or (P={len(self.task_prompts)}, T, Q, D) "
                    f"with hde_mask (P, T, Q) (one per task prompt), got {self.hde.shape} / {self.hde_mask.shape}"
                )
        for name in ("state", "actions", "privileged", "extra", "hde"):
            _check_finite(getattr(self, name), name, self.key)

    def to_wds(self) -> dict[str, Any]:
        self.validate()  # the arrays may have been replaced since construction (e.g. hde added)
        meta = {
            "format": EPISODE_FORMAT,
            "version": FORMAT_VERSION,
            "env_id": self.env_id,
            "control_mode": self.control_mode,
            "seed": int(self.seed),
            "success": bool(self.success),
            "task_prompts": self.task_prompts,
            "step_texts": self.step_texts,
            "num_frames": len(self.rgb),
        }
        out = {
            "__key__": self.key,
            "json": json.dumps(meta).encode(),
            "rgb.npy": _npy(self.rgb),
            "state.npy": _npy(self.state.astype(np.float32)),
            "actions.npy": _npy(self.actions.astype(np.float32)),
            "step.npy": _npy(self.step.astype(np.int64)),
        }
        if self.privileged is not None:
            out["privileged.npy"] = _npy(self.privileged.astype(np.float32))
        if self.extra is not None:
            out["extra.npy"] = _npy(self.extra.astype(np.float32))
        if self.hde is not None:
            out["hde.npy"] = _npy(self.hde.astype(np.float16))
            out["hde_mask.npy"] = _npy(self.hde_mask.astype(bool))
        return out

    @classmethod
    def from_wds(cls, sample: dict[str, Any], load_rgb: bool = True) -> Episode:
        meta = _meta(sample, EPISODE_FORMAT)
        _require(
            meta,
            {
                "env_id": str,
                "control_mode": str,
                "seed": int,
                "success": bool,
                "task_prompts": list,
                "step_texts": list,
                "num_frames": int,
            },
        )
        arrays = {}
        for name in ("rgb", "state", "actions", "step"):
            k = f"{name}.npy"
            if k not in sample:
                raise BadSample(f"member {k!r} is missing")
            if name == "rgb" and not load_rgb:
                continue
            arrays[name] = _unnpy(sample[k], k)
        if not load_rgb:
            arrays["rgb"] = np.zeros((meta["num_frames"], 1, 1, 3), np.uint8)
        priv = _unnpy(sample["privileged.npy"], "privileged.npy") if "privileged.npy" in sample else None
        extra = _unnpy(sample["extra.npy"], "extra.npy") if "extra.npy" in sample else None
        hde = _unnpy(sample["hde.npy"], "hde.npy") if "hde.npy" in sample else None
        hde_mask = _unnpy(sample["hde_mask.npy"], "hde_mask.npy") if "hde_mask.npy" in sample else None
        if len(arrays["rgb"]) != meta["num_frames"]:
            raise BadSample(f"json says {meta['num_frames']} frames but rgb has {len(arrays['rgb'])}")
        return cls(
            key=sample.get("__key__", "?"),
            rgb=arrays["rgb"],
            state=arrays["state"].astype(np.float32),
            actions=arrays["actions"].astype(np.float32),
            step=arrays["step"].astype(np.int64),
            step_texts=meta["step_texts"],
            task_prompts=meta["task_prompts"],
            env_id=meta["env_id"],
            control_mode=meta["control_mode"],
            seed=meta["seed"],
            success=meta["success"],
            privileged=None if priv is None else priv.astype(np.float32),
            extra=None if extra is None else extra.astype(np.float32),
            hde=hde,
            hde_mask=hde_mask,
        )
