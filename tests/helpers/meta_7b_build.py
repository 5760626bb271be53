"""Builds the ``7b`` preset (MoTVLA-14B, BAGEL-shaped) for a device in bf16 the way ``load_stage1`` builds a base
read from weight directories (:class:`motvla.inference.placement.DeviceBuild`), with the device the meta device and
the files' tensors stood in by meta tensors: nothing is read or allocated for the weights. Prints one JSON line:
the bytes of floating tensors computed on the CPU (the largest one, their sum), the process's peak resident memory
before and after, and the devices and dtypes of every tensor of the result. Run in its own process (under a limit
on its data segment) by tests/test_placement.py."""

import json
import resource

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from motvla.inference.placement import DeviceBuild, Placement
from motvla.model import MoTVLA, loading
from motvla.model.config import preset

EMPTY = {torch.ops.aten.empty.memory_format, torch.ops.aten.empty_strided.default}


class CPUFloats(TorchDispatchMode):
    """Records every floating tensor an op makes on the CPU: those computed (values written), apart from the
    empty ones a module's constructor makes before each parameter moves to the meta device."""

    def __init__(self):
        super().__init__()
        self.computed, self.largest, self.empty = 0, 0, 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in out if isinstance(out, (tuple, list)) else (out,):
            if isinstance(t, torch.Tensor) and t.device.type == "cpu" and t.is_floating_point():
                n = t.numel() * t.element_size()
                if func in EMPTY:
                    self.empty += n
                else:
                    self.computed += n
                    self.largest = max(self.largest, n)
        return out


def main() -> None:
    config = preset("7b")
    with torch.device("meta"):
        shapes = MoTVLA(config)
    groups = shapes.parameter_groups()
    held = {
        n for g in ("generalist", "vision", "connector") for n in groups[g]
    }  # what a BAGEL directory holds
    weights = {n: torch.empty(p.shape, dtype=torch.bfloat16, device="meta")
               for n, p in shapes.named_parameters() if n in held}  # fmt: skip
    plan = loading.BuildPlan(config, None, weights, "a 7b-shaped BAGEL directory", ("generalist", "vision",
                             "connector"), True)  # fmt: skip
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    build = DeviceBuild(Placement(torch.device("meta"), torch.bfloat16))
    with CPUFloats() as seen:
        model = loading.build(MoTVLA, plan, build)
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    params = list(model.named_parameters())
    fp32_bytes = sum(p.numel() for _, p in params) * 4
    floats = [t for _, t in [*params, *model.named_buffers()] if t.is_floating_point()]
    print(json.dumps({
        "parameters": sum(p.numel() for _, p in params),
        "fp32_backbone_bytes": fp32_bytes,
        "computed_cpu_bytes": seen.computed,
        "largest_computed_cpu_bytes": seen.largest,
        "empty_cpu_bytes": seen.empty,
        "peak_rss_before": before,
        "peak_rss_after": after,
        "param_devices": sorted({str(p.device) for _, p in params}),
        "float_dtypes": sorted({str(t.dtype) for t in floats}),
        "used": build.used,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
