"""Distributed strategies as configuration: DeepSpeed ZeRO on GPUs and on CPU, FSDP2 over MoT layers.

The strategy of a run is a YAML fragment (``configs/strategy/*.yaml``) given as a second ``--config``; the
stage modules and the data do not change with it.

- :class:`DeepSpeedStrategy` is Lightning's, made to run on CPU processes as well (gloo; DeepSpeed's ``cpu``
  accelerator). Lightning's refuses anything but CUDA; on CPU three CUDA-only assumptions are lifted: the guard
  in ``setup_environment``, the device-index check of ``setup_distributed`` and the ``device_rank`` (the CUDA
  index) given to ``deepspeed.initialize``, which is the local rank on CPU. On GPUs it is Lightning's
  strategy, unchanged.
- :func:`shard_mot` applies FSDP2's ``fully_shard`` to a :class:`motvla.model.MoTVLA` under Lightning's
  ``ModelParallelStrategy``: each MoT layer (the generalist's and the expert's halves, which run together in
  every forward) is one sharding unit, then the rest (embeddings, head, vision tower, queries) one more. The
  stage modules call it from ``configure_model`` when the strategy gives them a device mesh.
"""

from __future__ import annotations

import argparse
import os
from contextlib import contextmanager
from typing import Any

import torch
from lightning.pytorch.strategies import DeepSpeedStrategy as _LightningDeepSpeed
from lightning.pytorch.strategies import ModelParallelStrategy

from motvla.core.errors import MissingPathError


def _on_cpu() -> bool:
    return not torch.cuda.is_available()


# DeepSpeed picks its accelerator when first imported, and anything may import it (Lightning, or jsonargparse
# reading the strategy's signature): on a machine without CUDA say "cpu" first, which also keeps its
# auto-detection warning off stdout (it broke `motvla fit --print_config`).
if _on_cpu():
    os.environ.setdefault("DS_ACCELERATOR", "cpu")


class DeepSpeedStrategy(_LightningDeepSpeed):
    """Lightning's DeepSpeed strategy, also on CPU processes (gloo). Same arguments as Lightning's
    (``stage``, ``offload_optimizer``, ``offload_parameters``, ``config`` = a DeepSpeed JSON file, ...).

    A preset is built whole on each process and partitioned by ``deepspeed.initialize``; under ZeRO-3 a model read
    from weight directories is built straight into the partitions (:meth:`sharded_build`), never whole.

    Lightning's options that Lightning's docstrings leave undocumented (``--help`` shows them without text:
    jsonargparse reads an inherited option's help from the class that declares it, not from this one):
    ``accelerator``, ``parallel_devices``, ``cluster_environment`` and ``precision_plugin`` are filled in by the
    Trainer (from ``trainer.accelerator``, ``devices``, ``plugins`` and ``precision``: leave them unset);
    ``process_group_backend`` is the torch.distributed backend (Lightning's; default nccl on GPU, gloo on CPU);
    ``timeout`` the process group's timeout for collectives (Lightning's; default 30 minutes).
    """

    strategy_name = "motvla_deepspeed"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        if _on_cpu():
            kwargs.setdefault("process_group_backend", "gloo")
        if isinstance(kwargs.get("config"), str | os.PathLike):
            kwargs["config"] = deepspeed_config_path(kwargs["config"])
        super().__init__(*args, **kwargs)

    def _cpu(self) -> bool:
        return self.root_device.type == "cpu"

    def setup_environment(self) -> None:
        if not self._cpu():
            return super().setup_environment()
        # Lightning's refuses a non-CUDA accelerator here; the parallel strategy's set-up is what remains
        from lightning.pytorch.strategies import DDPStrategy

        DDPStrategy.setup_environment(self)

    def setup_distributed(self) -> None:
        if not self._cpu():
            return super().setup_distributed()
        from lightning.fabric.utilities.seed import reset_seed

        reset_seed()
        self.set_world_ranks()
        self._init_deepspeed_distributed()

    def _device_rank(self) -> int:
        index = self.root_device.index
        return self.local_rank if index is None else index

    def _setup_model_and_optimizer(self, model, optimizer, lr_scheduler=None):
        import deepspeed

        engine, opt, _, _ = deepspeed.initialize(
            args=argparse.Namespace(device_rank=self._device_rank()),
            config=self.config,
            model=model,
            model_parameters=filter(lambda p: p.requires_grad, model.parameters()),
            optimizer=optimizer,
            lr_scheduler=lr_scheduler,
            dist_init_required=False,
        )
        return engine, opt

    def _initialize_deepspeed_inference(self, model) -> None:
        if not self._cpu():
            return super()._initialize_deepspeed_inference(model)
        # Lightning's reads root_device.index (None on CPU) for device_rank; the same with the local rank
        import deepspeed
        from lightning.pytorch.strategies.deepspeed import remove_module_hooks

        config: dict[str, Any] = {"train_micro_batch_size_per_gpu": 1}
        for k in ("fp16", "bf16"):
            if k in self.config:
                config[k] = self.config[k]
        if self.zero_stage_3:
            config["zero_allow_untested_optimizer"] = self.config["zero_allow_untested_optimizer"]
            config["zero_optimization"] = self.config["zero_optimization"]
        remove_module_hooks(model)
        self.model, _, _, _ = deepspeed.initialize(
            args=argparse.Namespace(device_rank=self._device_rank()),
            config=config,
            model=model,
            optimizer=None,
            lr_scheduler=None,
            model_parameters=[],
            dist_init_required=False,
        )

    @contextmanager
    def model_sharded_context(self):
        # a preset is built whole on each process and partitioned by deepspeed.initialize; a model read from weight
        # directories is built into the partitions by the stage (see sharded_build)
        yield

    def sharded_build(self) -> Zero3Build | None:
        """Under ZeRO-3, how a stage builds a model read from weight directories straight into the partitions
        (:class:`Zero3Build`); None under ZeRO-1/2 (every process holds the whole model)."""
        self._init_config_if_needed()
        return Zero3Build(self.config, self.remote_device) if self.zero_stage_3 else None

    def load_checkpoint(self, checkpoint_path, weights_only=None) -> dict[str, Any]:
        # DeepSpeed's engine unpickles its files with weights_only=False: look at every file first (#14's
        # guarantee), then have the engine read them with the safe loader (what is read is what was checked)
        engine = self.deepspeed_engine
        if engine is None:
            return _checked_load(super().load_checkpoint, self, checkpoint_path, weights_only)
        inner = engine.checkpoint_engine
        engine.checkpoint_engine = SafeReads(inner)
        try:
            return _checked_load(super().load_checkpoint, self, checkpoint_path, weights_only)
        finally:
            engine.checkpoint_engine = inner


class SafeReads:
    """A DeepSpeed checkpoint engine whose ``load`` reads with
    :func:`motvla.inference.checkpoints.safe_deepspeed_load` (weights_only, DeepSpeed's own types allowed); saving
    and everything else is the engine's own."""

    def __init__(self, inner: Any) -> None:
        self._inner = inner

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def load(self, path, map_location=None):
        from motvla.inference.checkpoints import safe_deepspeed_load

        return safe_deepspeed_load(path, map_location)


class FSDP2Strategy(ModelParallelStrategy):
    """FSDP2 over every process: Lightning's ``ModelParallelStrategy`` with the data-parallel (sharding) group
    spanning all processes of all nodes and no tensor parallelism (Lightning's ``"auto"`` would make the
    sharding group the nodes and the processes of a node a tensor-parallel group). The stage modules shard
    the model in ``configure_model`` with :func:`shard_mot`.

    Lightning's options that Lightning's docstring leaves undocumented (``--help`` shows them without text, as for
    :class:`DeepSpeedStrategy`): ``process_group_backend``, the torch.distributed backend (Lightning's; default nccl
    on GPU, gloo on CPU), and ``timeout``, the process group's timeout for collectives (Lightning's; default 30
    minutes)."""

    strategy_name = "motvla_fsdp2"

    def __init__(self, save_distributed_checkpoint: bool = True, **kwargs: Any) -> None:
        super().__init__(
            data_parallel_size="auto",
            tensor_parallel_size=1,
            save_distributed_checkpoint=save_distributed_checkpoint,
            **kwargs,
        )

    def setup_environment(self) -> None:
        if self._data_parallel_size == "auto":
            self._data_parallel_size = self.num_nodes * self.num_processes
        super().setup_environment()

    def load_checkpoint(self, checkpoint_path, weights_only=None) -> dict[str, Any]:
        # torch's distributed checkpoint unpickles its byte entries (the optimizer's param_groups) with
        # weights_only=False: Lightning's reader is given the planner that reads them safely
        import lightning.fabric.strategies.model_parallel as lightning_mp

        read = lightning_mp._distributed_checkpoint_load
        lightning_mp._distributed_checkpoint_load = safe_distributed_checkpoint_load
        try:
            return _checked_load(super().load_checkpoint, self, checkpoint_path, weights_only)
        finally:
            lightning_mp._distributed_checkpoint_load = read

    def sharded_build(self) -> FSDP2Build:
        """How a stage builds a model read from weight directories straight into the FSDP2 shards."""
        return FSDP2Build(self._device_mesh, self.root_device)


def _checked_load(load, strategy, checkpoint_path, weights_only) -> dict[str, Any]:
    """A strategy's ``load_checkpoint`` after :func:`motvla.inference.checkpoints.check_sharded_checkpoint` has
    looked at every file of a sharded directory (on every process: they read the same shared directory). A
    single file goes to the strategy's checkpoint IO as before (the stages' ``AtomicCheckpointIO`` reads it
    safely)."""
    from pathlib import Path

    from motvla.inference.checkpoints import check_sharded_checkpoint

    path = Path(strategy.broadcast(str(checkpoint_path)))
    if path.is_dir():
        check_sharded_checkpoint(path)
    return load(path, weights_only)


def safe_distributed_checkpoint_load(module_state: dict[str, Any], path) -> None:
    """Lightning's ``_distributed_checkpoint_load`` with :func:`motvla.inference.checkpoints.safe_load_planner`."""
    from torch.distributed.checkpoint import load

    from motvla.inference.checkpoints import dcp_errors, safe_load_planner

    with dcp_errors():
        load(module_state, checkpoint_id=path, planner=safe_load_planner())


def deepspeed_config_path(path: str | os.PathLike) -> str:
    """A DeepSpeed JSON path as given (relative to the working directory), else relative to the repository
    (``configs/deepspeed/zero3.json`` works from any directory of a source checkout)."""
    from pathlib import Path

    p = Path(path)
    if p.is_file() or p.is_absolute():
        return str(p)
    repo = Path(__file__).resolve().parents[3] / p
    if repo.is_file():
        return str(repo)
    raise MissingPathError(
        f"no DeepSpeed config at {p} (nor at {repo}); pass the path of a JSON file such as configs/deepspeed/zero3.json"
    )


# Entry points of the model other than ``forward`` that run its own (root-unit) parameters
_ROOT_METHODS = ("generalist_logits", "generalist_hidden", "joint_forward", "slow_reason")


def shard_mot(model: torch.nn.Module, mesh: Any) -> torch.nn.Module:
    """FSDP2 over a :class:`motvla.model.MoTVLA`: one ``fully_shard`` unit per half of each MoT layer (the
    generalist's and the expert's: the fast path runs every generalist half over the prefix first, then every
    expert half over the queries, so each unit is gathered once per pass, and the frozen halves' units reduce no
    gradient), then the root (embeddings, head, norms, vision tower, queries). The layers are driven through
    their halves' ``qkv`` / ``finish`` and the root through the entry points in ``_ROOT_METHODS`` besides
    ``forward``, so those are registered as forward methods (FSDP2 gathers a unit's parameters around them).
    FSDP2 keeps ``requires_grad`` per parameter: the frozen generalist gets no gradient and no optimizer state."""
    from torch.distributed.fsdp import fully_shard, register_fsdp_forward_method

    dp = _data_parallel(mesh)
    for layer in model.layers:
        for half in (layer.gen, layer.exp):
            fully_shard(half, mesh=dp)
            for name in ("qkv", "finish"):
                register_fsdp_forward_method(half, name)
    fully_shard(model, mesh=dp)
    for name in _ROOT_METHODS:
        if hasattr(model, name):
            register_fsdp_forward_method(model, name)
    return model


def _data_parallel(mesh: Any) -> Any:
    return mesh["data_parallel"] if "data_parallel" in (mesh.mesh_dim_names or ()) else mesh


def shard_action_expert(expert: torch.nn.Module, mesh: Any) -> torch.nn.Module:
    """FSDP2 over a :class:`motvla.model.action_expert.ActionExpert`: one ``fully_shard`` unit per DiT block and
    one for the frame encoder, then the root (projections, positions, output head). Training calls the root's
    ``forward`` only (it encodes the conditioning itself); evaluation uses a whole copy of the EMA weights."""
    from torch.distributed.fsdp import fully_shard

    dp = _data_parallel(mesh)
    for blk in expert.blocks:
        fully_shard(blk, mesh=dp)
    if expert.images is not None:
        fully_shard(expert.images, mesh=dp)
    fully_shard(expert, mesh=dp)
    return expert


def held_by_process(model: torch.nn.Module, optimizer: Any = None) -> dict[str, int]:
    """What this process holds of ``model`` and its optimizer's state, measured on the tensors (not computed):
    parameter elements and bytes (a ZeRO-3 partition ``ds_tensor``, an FSDP2 shard's local tensor, else the whole
    tensor), the model's total and trainable elements, and the optimizer state's elements and bytes (AdamW's
    moments; DeepSpeed's wrapper unwrapped). An FSDP2 unit left gathered after a forward counts whole: reshard
    first to see what is held at rest."""

    def local(t):
        return t.ds_tensor if hasattr(t, "ds_tensor") else (t.to_local() if hasattr(t, "to_local") else t)

    def full_numel(p) -> int:
        return p.ds_numel if hasattr(p, "ds_numel") else p.numel()  # a DTensor's numel is the global one

    params = list(model.parameters())
    out = {
        "local_params": sum(local(p).numel() for p in params),
        "local_param_bytes": sum(local(p).numel() * p.element_size() for p in params),
        "total_params": sum(full_numel(p) for p in params),
        "trainable_params": sum(full_numel(p) for p in params if p.requires_grad),
        "optimizer_state": 0,
        "optimizer_bytes": 0,
    }
    inner = getattr(optimizer, "optimizer", optimizer)
    for st in getattr(inner, "state", {}).values():
        for t in st.values():
            if torch.is_tensor(t) and t.dim() > 0:
                out["optimizer_state"] += local(t).numel()
                out["optimizer_bytes"] += local(t).numel() * t.element_size()
    return out


# ------------------------------------------------------------------ building a model into the shards


class FSDP2Build:
    """How :func:`motvla.model.loading.build` builds into FSDP2 shards: parameters made on the meta device (buffers
    for real), :func:`shard_mot` over ``mesh``, each process's shards allocated on ``device``, and each tensor of
    the files read for this process's rows only."""

    def __init__(self, mesh: Any, device: torch.device | str) -> None:
        self.mesh, self.device = mesh, torch.device(device)

    def context(self):
        from motvla.model.loading import params_on_meta

        return params_on_meta()

    def place(self, model: torch.nn.Module) -> None:
        shard_mot(model, self.mesh)
        # to_empty replaces the buffers too; they were computed at build (RoPE frequencies, position ids)
        buffers = {n: b.detach().to("cpu", copy=True) for n, b in model.named_buffers()}
        model.to_empty(device=self.device)
        with torch.no_grad():
            for n, b in model.named_buffers():
                b.copy_(buffers[n])

    @staticmethod
    def local(p: torch.Tensor) -> torch.Tensor:
        return p.to_local() if hasattr(p, "to_local") else p

    def write(self, param: torch.Tensor, value: Any) -> None:
        """This process's rows of the whole tensor ``value`` (a tensor, or a LazyTensor read here: only those rows
        when it has no transform), cut locally without communication; a plain tensor gets all of it."""
        from motvla.model.weights import LazyTensor

        rows = _own_rows(param)
        if rows is not None and isinstance(value, LazyTensor) and not value.transformed:
            param.to_local().copy_(value.load(rows))
            return
        full = value.load() if isinstance(value, LazyTensor) else value
        if not hasattr(param, "device_mesh"):
            param.copy_(full)
            return
        from torch.distributed.tensor import distribute_tensor

        part = distribute_tensor(
            full.to(param.dtype), param.device_mesh, param.placements, src_data_rank=None
        )
        param.to_local().copy_(part.to_local())


def _own_rows(param: torch.Tensor) -> tuple[int, int] | None:
    """The rows ``start:stop`` this process holds of an FSDP2 parameter sharded along dimension 0 on a 1-D mesh
    (``Shard(0)`` cuts as ``torch.chunk`` does: ``ceil(n / world)`` rows per process, the last ones short or
    empty); None for any other layout."""
    from torch.distributed.tensor import Shard

    mesh = getattr(param, "device_mesh", None)
    if mesh is None or mesh.ndim != 1 or tuple(param.placements) != (Shard(0),):
        return None
    n, world, rank = param.shape[0], mesh.size(), mesh.get_local_rank()
    per = -(-n // world)
    start = min(n, rank * per)
    return start, min(n, start + per)


class Zero3Build:
    """How :func:`motvla.model.loading.build` builds into DeepSpeed ZeRO-3 partitions: inside ``deepspeed.zero.Init``
    (each module's parameters partitioned as soon as it is made, so no process ever holds the whole model), then
    each process writes its own partition (``ds_tensor``: the parameter flattened, padded to ``world`` equal parts,
    part ``rank``), reading from the files only the rows that cover it. ``deepspeed.initialize`` takes the
    partitioned parameters as they are."""

    def __init__(self, config: dict[str, Any], remote_device: str | None = None) -> None:
        self.config, self.remote_device = config, remote_device

    @contextmanager
    def context(self):
        import deepspeed
        from transformers.initialization import no_init_weights

        # no random init: zero.Init leaves each module's parameters empty once it is made, so an outer module's
        # init (SigLIP's, transformers') would find nothing to fill; every tensor is written afterwards anyway
        with (
            no_init_weights(),
            deepspeed.zero.Init(remote_device=self.remote_device, config_dict_or_path=self.config),
        ):
            yield

    def place(self, model: torch.nn.Module) -> None:
        pass  # partitioned by zero.Init as it was built

    @staticmethod
    def local(p: torch.Tensor) -> torch.Tensor:
        return p.ds_tensor if hasattr(p, "ds_tensor") else p

    def write(self, param: torch.Tensor, value: Any) -> None:
        import math

        import torch.distributed as dist

        from motvla.model.weights import LazyTensor

        if not hasattr(param, "ds_tensor"):
            param.copy_(value.load() if isinstance(value, LazyTensor) else value)
            return
        part = param.ds_tensor
        size = part.numel()
        start = dist.get_rank(group=param.ds_process_group) * size
        stop = min(param.ds_numel, start + size)
        if start >= stop:
            return  # this process's partition is padding only
        shape = tuple(param.ds_shape)
        row = math.prod(shape[1:]) if len(shape) > 1 else 1
        r0, r1 = start // row, -(-stop // row)
        if isinstance(value, LazyTensor) and not value.transformed and len(shape) >= 1:
            rows = value.load((r0, r1))
        else:
            full = value.load() if isinstance(value, LazyTensor) else value
            rows = full.reshape(shape)[r0:r1] if len(shape) >= 1 else full.reshape(1)
        flat = rows.reshape(-1)[start - r0 * row : stop - r0 * row]
        part.view(-1)[: stop - start].copy_(flat.to(part.dtype))
