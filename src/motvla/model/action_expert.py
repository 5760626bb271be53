"""The action expert: a diffusion transformer (DiT) over ``H_A`` noisy action tokens.

The diffusion timestep enters every block through adaptive layer norm (shift / scale / gate per
sub-layer, produced by a zero-initialised linear layer: adaLN-Zero, so every block starts as the
identity and the output starts at zero). The action tokens attend to themselves and, through
cross-attention, to the conditioning tokens (the paper's state space, section 3.1):

* h^DE: the domain expert's hidden states at the Q query positions (fast reasoning), projected, with
  their mask (queries after the first EOS are ignored);
* visual features of the last ``H_I`` frames (a small trainable CNN, ``image_grid**2`` tokens per frame);
* robot-state tokens of the same ``H_I`` frames (one per frame, or one per part with ``state_split``), and with
  ``target_parts`` a target token per frame: the candidate object the words pick (not in the paper; off by default).

Attention and feed-forward layers, the sinusoidal timestep projection and its MLP are diffusers'
building blocks. Axis legend: ``B`` batch, ``H_A`` action horizon, ``H_I`` observation horizon,
``D_a`` / ``D_s`` action / state dims, ``Q`` queries, ``D`` backbone width, ``W`` expert width.
"""

from __future__ import annotations

import itertools
import re

import torch
import torch.nn as nn
from diffusers.models.attention import FeedForward
from diffusers.models.attention_processor import Attention
from diffusers.models.embeddings import TimestepEmbedding, Timesteps

from motvla.core.errors import DataError
from motvla.model.action_config import (  # noqa: F401  (imported from here by earlier code)
    ActionExpertConfig,
    ActionExpertOverrides,
)


def _stride2_trunk(chans: list[int]) -> list[nn.Module]:
    """Stride-2 3x3 convolutions through ``chans``, each with GroupNorm(8) and SiLU: the image encoders' trunk."""
    layers: list[nn.Module] = []
    for cin, cout in itertools.pairwise(chans):
        layers += [nn.Conv2d(cin, cout, 3, stride=2, padding=1), nn.GroupNorm(8, cout), nn.SiLU()]
    return layers


def _state_mlp(d: int, width: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d, width), nn.SiLU(), nn.Linear(width, width))


def _unit_range(frames: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) in [-1, 1]."""
    return frames.permute(0, 3, 1, 2).to(dtype) / 127.5 - 1.0


class FrameEncoder(nn.Module):
    """(N, H, W, 3) uint8 frames -> (N, image_grid**2, W) tokens: four stride-2 convolutions, then a grid pool."""

    def __init__(self, width: int, grid: int) -> None:
        super().__init__()
        self.net = nn.Sequential(*_stride2_trunk([3, 32, 64, 128, width]))
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.proj = nn.Linear(width, width)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = self.pool(self.net(_unit_range(frames, self.proj.weight.dtype))).flatten(2).transpose(1, 2)
        return self.proj(x)


class KeypointEncoder(nn.Module):
    """(N, H, W, 3) uint8 frames -> (N, 1, W) tokens: three stride-2 convolutions and a stride-1 one, K heat maps
    on the 1/8 grid, a spatial softmax (learned temperature) to each map's expected (x, y) in [-1, 1], then a
    linear layer of the 2K coordinates (diffusion policy's ResNet + SpatialSoftmax, at this machine's size)."""

    def __init__(self, width: int, num_keypoints: int) -> None:
        super().__init__()
        layers = _stride2_trunk([3, 32, 64, 128])
        layers += [
            nn.Conv2d(128, 128, 3, padding=1),
            nn.GroupNorm(8, 128),
            nn.SiLU(),
            nn.Conv2d(128, num_keypoints, 1),
        ]
        self.net = nn.Sequential(*layers)
        # (1,), not a scalar: FSDP2's fully_shard refuses 0-d parameters
        self.log_temp = nn.Parameter(torch.zeros(1))
        self.proj = nn.Linear(2 * num_keypoints, width)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # the first keypoint checkpoints stored log_temp as a 0-d tensor
        key = prefix + "log_temp"
        if key in state_dict and state_dict[key].ndim == 0:
            state_dict[key] = state_dict[key].reshape(1)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def keypoints(self, frames: torch.Tensor) -> torch.Tensor:
        """(N, K, 2) expected (x, y) of each heat map, in [-1, 1]."""
        x = _unit_range(frames, self.proj.weight.dtype)
        maps = self.net(x)
        N, K, h, w = maps.shape
        p = torch.softmax(maps.flatten(2) / self.log_temp.exp(), dim=-1).view(N, K, h, w)
        ys = torch.linspace(-1, 1, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1, 1, w, device=x.device, dtype=x.dtype)
        return torch.stack([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], dim=-1)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.proj(self.keypoints(frames).flatten(1))[:, None]


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    """Self-attention, cross-attention to the conditioning tokens, feed-forward; each adaLN-Zero modulated."""

    def __init__(self, width: int, heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(width, heads=heads, dim_head=width // heads, dropout=dropout, bias=True)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.cross = Attention(
            width, cross_attention_dim=width, heads=heads, dim_head=width // heads, dropout=dropout, bias=True
        )
        self.norm3 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ff = FeedForward(width, mult=mlp_ratio, dropout=dropout, activation_fn="gelu-approximate")
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 9 * width))
        nn.init.zeros_(self.ada[1].weight)
        nn.init.zeros_(self.ada[1].bias)

    def forward(
        self, x: torch.Tensor, c: torch.Tensor, cond: torch.Tensor, cond_mask: torch.Tensor
    ) -> torch.Tensor:
        s1, b1, g1, s2, b2, g2, s3, b3, g3 = self.ada(c).chunk(9, dim=-1)
        x = x + g1[:, None] * self.attn(_modulate(self.norm1(x), s1, b1))
        # cond_mask (B, L) bool -> (B, 1, L): diffusers repeats it over heads; True = attend
        x = x + g2[:, None] * self.cross(
            _modulate(self.norm2(x), s2, b2), encoder_hidden_states=cond, attention_mask=cond_mask[:, None]
        )
        return x + g3[:, None] * self.ff(_modulate(self.norm3(x), s3, b3))


class ActionExpert(nn.Module):
    """epsilon_theta(A_k, k | images, state, h^DE): predicts the noise of a noisy (B, H_A, D_a) action chunk."""

    def __init__(self, config: ActionExpertConfig) -> None:
        super().__init__()
        self.config = c = config
        W = c.width
        self.action_in = nn.Linear(c.action_dim, W)
        self.action_pos = nn.Parameter(torch.randn(c.action_horizon, W) * 0.02)
        self.time_proj = Timesteps(W, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embed = TimestepEmbedding(W, W)
        self.frame_pos = nn.Parameter(torch.randn(c.obs_horizon, W) * 0.02)
        if c.state_split:
            self.state_in = nn.ModuleList([_state_mlp(d, W) for d in c.state_split])
            self.state_part = nn.Parameter(torch.randn(len(c.state_split), W) * 0.02)
        else:
            self.state_in = _state_mlp(c.state_dim, W)
        self.images: nn.Module | None = None
        if c.use_images:
            self.images = (
                FrameEncoder(W, c.image_grid)
                if c.image_encoder == "grid"
                else KeypointEncoder(W, c.num_keypoints)
            )
            self.image_pos = nn.Parameter(torch.randn(self.tokens_per_frame, W) * 0.02)
        if c.aux_dim:
            self.aux_head = nn.Sequential(nn.Linear(W, W), nn.SiLU(), nn.Linear(W, c.aux_dim))
        if c.hde_dim is not None:
            self.hde_in = nn.Sequential(nn.LayerNorm(c.hde_dim), nn.Linear(c.hde_dim, W))
            self.hde_pos = nn.Parameter(torch.randn(c.num_queries, W) * 0.02)
            if c.hde_global:
                # zero-initialised: at step 0 the expert is the cross-attention-only one
                self.hde_global = nn.Sequential(nn.Linear(W, W), nn.SiLU(), nn.Linear(W, W))
                nn.init.zeros_(self.hde_global[2].weight)
                nn.init.zeros_(self.hde_global[2].bias)
        if c.target_parts:
            self.target_q = nn.Linear(W, W)
            self.target_k = nn.Linear(W, W)
            self.target_in = _state_mlp(c.state_split[c.target_parts[0]], W)
            self.target_embed = nn.Parameter(torch.randn(W) * 0.02)
        self.type_embed = nn.Parameter(torch.randn(3, W) * 0.02)  # state, image, h^DE tokens
        self.cond_norm = nn.LayerNorm(W)
        self.blocks = nn.ModuleList([DiTBlock(W, c.heads, c.mlp_ratio, c.dropout) for _ in range(c.depth)])
        self.norm_out = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.ada_out = nn.Sequential(nn.SiLU(), nn.Linear(W, 2 * W))
        self.out = nn.Linear(W, c.action_dim)
        for m in (self.ada_out[1], self.out):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    @property
    def tokens_per_frame(self) -> int:
        c = self.config
        return c.image_grid**2 if c.image_encoder == "grid" else 1

    def _check(self, name: str, x: torch.Tensor | None, shape: tuple) -> None:
        if x is None:
            raise DataError(f"the action expert needs {name!r} ({shape}) but got None")
        if tuple(x.shape[1:]) != shape:
            raise DataError(
                f"{name} has shape {tuple(x.shape)}, expected (B, {', '.join(map(str, shape))}); the data do not "
                "match the action expert's configuration (obs_horizon, state_keys, image size, backbone width)."
            )

    def encode_condition(
        self,
        state: torch.Tensor,
        rgb: torch.Tensor | None = None,
        hde: torch.Tensor | None = None,
        hde_mask: torch.Tensor | None = None,
        return_frames: bool = False,
    ) -> tuple[torch.Tensor, ...]:
        """Conditioning tokens (B, L, W) and their mask (B, L), computed once per action chunk (and, with
        ``return_frames``, each frame's visual tokens (B, H_I, tokens per frame, W) before their embeddings).

        Args:
            state: (B, H_I, D_s) normalised state window.
            rgb: (B, H_I, H, W, 3) uint8 frames (when ``use_images``).
            hde, hde_mask: (B, Q, D) h^DE and (B, Q) bool (when ``hde_dim`` is set).
        """
        c = self.config
        self._check("state", state, (c.obs_horizon, c.state_dim))
        B = state.shape[0]
        dt = self.action_in.weight.dtype
        frames_out = None
        state = state.to(dt)
        s = self._state_tokens(state)
        h = self._hde_tokens(hde, hde_mask, B, state.device) if c.hde_dim is not None else None
        # with target_parts, the candidates reach the chunk through the target token alone (see ActionExpertConfig)
        kept = [i for i in range(s.shape[2]) if i not in (c.target_parts or ())]
        toks = [s[:, :, kept].flatten(1, 2)]
        masks = [torch.ones(B, toks[0].shape[1], dtype=torch.bool, device=state.device)]
        if c.target_parts:
            toks.append(self._target_token(state, s, *h))
            masks.append(torch.ones(B, c.obs_horizon, dtype=torch.bool, device=state.device))
        if self.images is not None:
            self._check("rgb", rgb, (c.obs_horizon, c.image_size, c.image_size, 3))
            f = self.images(rgb.flatten(0, 1)).view(B, c.obs_horizon, self.tokens_per_frame, -1)
            if return_frames:
                frames_out = f
            f = f + self.frame_pos[:, None] + self.image_pos[None] + self.type_embed[1]
            toks.append(f.flatten(1, 2))
            masks.append(torch.ones(B, f.shape[1] * f.shape[2], dtype=torch.bool, device=state.device))
        if h is not None:  # last: hde_global reads the last num_queries tokens
            toks.append(h[0])
            masks.append(h[1])
        out = self.cond_norm(torch.cat(toks, 1)), torch.cat(masks, 1)
        return (*out, frames_out) if return_frames else out

    def _state_tokens(self, state: torch.Tensor) -> torch.Tensor:
        """(B, H_I, D_s) -> (B, H_I, parts, W) state tokens (one part without ``state_split``)."""
        c = self.config
        if not c.state_split:
            return (self.state_in(state) + self.frame_pos + self.type_embed[0])[:, :, None]
        parts = state.split(c.state_split, dim=-1)
        s = torch.stack([mlp(x) for mlp, x in zip(self.state_in, parts, strict=True)], 2)
        return s + self.frame_pos[:, None] + self.state_part[None] + self.type_embed[0]

    def _hde_tokens(
        self, hde: torch.Tensor | None, hde_mask: torch.Tensor | None, B: int, device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """h^DE projected to (B, Q, W) tokens, and their (B, Q) bool mask (all True when none is given)."""
        c = self.config
        self._check("hde", hde, (c.num_queries, c.hde_dim))
        mask = (
            hde_mask.bool()
            if hde_mask is not None
            else torch.ones(B, c.num_queries, dtype=torch.bool, device=device)
        )
        return self.hde_in(hde.to(self.action_in.weight.dtype)) + self.hde_pos + self.type_embed[2], mask

    @torch.no_grad()
    def target_choice(
        self, state: torch.Tensor, hde: torch.Tensor, hde_mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, K) the weight each candidate of ``target_parts`` gets from the words (what the target token reads)."""
        dt = self.action_in.weight.dtype
        h, m = self._hde_tokens(hde, hde_mask, state.shape[0], state.device)
        return self.target_weights(self._state_tokens(state.to(dt)), h, m)

    def target_weights(self, parts: torch.Tensor, h: torch.Tensor, hde_mask: torch.Tensor) -> torch.Tensor:
        """(B, K) softmax weights of the K candidate objects: the pooled h^DE's query against each candidate's key
        (its part tokens averaged over the frames). ``parts``: (B, H_I, parts, W) part tokens; ``h``: (B, Q, W)."""
        m = hde_mask[..., None].to(h.dtype)
        q = self.target_q((h * m).sum(1) / m.sum(1).clamp(min=1))  # (B, W)
        k = self.target_k(parts[:, :, self.config.target_parts].mean(1))  # (B, K, W)
        return torch.einsum("bw,bkw->bk", q, k).div(q.shape[-1] ** 0.5).softmax(-1)

    def _target_token(
        self, state: torch.Tensor, parts: torch.Tensor, h: torch.Tensor, hde_mask: torch.Tensor
    ) -> torch.Tensor:
        """(B, H_I, W): the chosen candidate's raw state per frame (a soft mix), read by the shared target MLP."""
        c = self.config
        w = self.target_weights(parts, h, hde_mask)
        self.last_choice = w.detach()  # what the policy records per plan, without a second pass
        pieces = state.split(c.state_split, dim=-1)
        raw = torch.stack([pieces[i] for i in c.target_parts], 2)  # (B, H_I, K, d)
        mixed = (w[:, None, :, None] * raw).sum(2)
        return self.target_in(mixed) + self.frame_pos + self.target_embed + self.type_embed[0]

    def forward(
        self,
        noisy_actions: torch.Tensor,
        timesteps: torch.Tensor,
        cond: torch.Tensor | None = None,
        cond_mask: torch.Tensor | None = None,
        return_aux: bool = False,
        **observation: torch.Tensor | None,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """(B, H_A, D_a) noisy actions, (B,) or () timesteps, conditioning from :meth:`encode_condition` -> (B, H_A, D_a).

        Without ``cond``, the conditioning is encoded here from ``observation`` (:meth:`encode_condition`'s
        ``state``, ``rgb``, ``hde``, ``hde_mask``): training does so, so that one call of the module uses all of its
        parameters (ZeRO-3 gathers a module's own parameters around its ``forward`` only). ``return_aux`` (with the
        observation, and ``aux_dim`` set) also returns the aux head's (B, H_I, aux_dim) prediction per frame."""
        aux = None
        if cond is None:
            if return_aux:
                if not self.config.aux_dim:
                    raise ValueError("return_aux needs an aux head (ActionExpertConfig.aux_dim > 0)")
                cond, cond_mask, frames = self.encode_condition(**observation, return_frames=True)
                aux = self.aux_head(frames.mean(2))
            else:
                cond, cond_mask = self.encode_condition(**observation)
        elif observation or return_aux:
            raise TypeError(
                "pass either cond / cond_mask or the observation, not both (return_aux needs the latter)"
            )
        c = self.config
        self._check("noisy_actions", noisy_actions, (c.action_horizon, c.action_dim))
        B = noisy_actions.shape[0]
        dt = self.action_in.weight.dtype
        t = timesteps.to(noisy_actions.device).reshape(-1).expand(B) if timesteps.numel() == 1 else timesteps
        emb = self.time_embed(self.time_proj(t).to(dt))
        if c.hde_global:
            # the h^DE tokens are the last num_queries of the conditioning (encode_condition appends them last)
            h, m = cond[:, -c.num_queries :], cond_mask[:, -c.num_queries :, None].to(cond.dtype)
            emb = emb + self.hde_global((h * m).sum(1) / m.sum(1).clamp(min=1))
        x = self.action_in(noisy_actions.to(dt)) + self.action_pos
        for blk in self.blocks:
            x = blk(x, emb, cond, cond_mask)
        shift, scale = self.ada_out(emb).chunk(2, dim=-1)
        eps = self.out(_modulate(self.norm_out(x), shift, scale))
        return (eps, aux) if return_aux else eps


def expected_shapes(config: ActionExpertConfig) -> dict[str, tuple[int, ...]]:
    """The state-dict shapes of :class:`ActionExpert` with ``config``, from a build on the meta device: no memory,
    whatever sizes the config declares (a checkpoint's weights are compared with it before the real build)."""
    with torch.device("meta"):
        return {k: tuple(v.shape) for k, v in ActionExpert(config).state_dict().items()}


def check_weights_match(config: ActionExpertConfig, shapes: dict[str, tuple[int, ...]], where: str) -> None:
    """Raises :class:`motvla.model.weights.CheckpointError` unless ``shapes`` (the weights' names and shapes, e.g.
    from a safetensors header) are those of an expert built with ``config``; nothing but the meta device is used.

    The counts of repeated modules (``depth`` blocks, ``state_split`` parts) are compared with the weights' first,
    so a config declaring millions of blocks is refused without building millions of (meta) modules. ``where``
    names the config and the weights in the error (e.g. ``DIR/policy.json and DIR/action_expert.safetensors``)."""
    from motvla.model.weights import CheckpointError, key_names

    c = config
    counts = [("blocks", c.depth, "depth")]
    if c.state_split:  # without it state_in is one MLP (its Sequential's indices are not parts)
        counts.append(("state_in", len(c.state_split), "state_split"))
    for prefix, declared, field in counts:
        found = {int(m.group(1)) for k in shapes if (m := re.match(rf"{prefix}\.(\d+)\.", k))}
        if len(found) != declared:
            raise CheckpointError(
                f"{where}: the config's action_expert.{field} gives {declared} {prefix} module(s) but the weights "
                f"hold {len(found)}; the config does not describe these weights (export the policy again)."
            )
    want = expected_shapes(c)

    def same(k: str, a: tuple, b: tuple) -> bool:  # the first keypoint checkpoints stored log_temp 0-d
        return a == b or (k.endswith("log_temp") and {a, b} == {(), (1,)})

    missing = sorted(set(want) - set(shapes))
    extra = sorted(set(shapes) - set(want))
    bad = [f"{k}: weights {tuple(shapes[k])} vs config {want[k]}" for k in want
           if k in shapes and not same(k, tuple(shapes[k]), want[k])]  # fmt: skip
    if missing or extra or bad:
        sizes = ", ".join(
            f"{k} {getattr(c, k)}" for k in ("width", "depth", "heads", "state_dim", "action_dim")
        )
        raise CheckpointError(
            f"{where}: the config's action_expert ({sizes}, ...) does not describe these weights: "
            + "; ".join(
                part
                for part in (
                    f"shapes differ: {key_names(bad, 4)}" if bad else "",
                    f"missing {key_names(missing, 4)}" if missing else "",
                    f"unexpected {key_names(extra, 4)}" if extra else "",
                )
                if part
            )
            + ". Nothing was built; export the policy again."
        )
