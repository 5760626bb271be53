"""Export the trained backbone as a ``MoTVLA.save_pretrained`` directory at the end of fit.

Used by the generalist pretraining of the embedded default (``stages/vlm_pt.yaml``): its output directory
is what stage 1 loads with ``model.init_dir``, the way a real run loads a pretrained VLM directory.
"""

from __future__ import annotations

import copy
import os
import shutil
from pathlib import Path

import lightning as L
from lightning.pytorch.utilities import rank_zero_info


class ExportPretrained(L.Callback):
    """Writes ``pl_module.model`` with ``save_pretrained`` to ``dirpath`` when fit ends (rank zero).

    Args:
        dirpath: the output directory; written to ``<dirpath>.tmp`` and renamed, so it is either the previous
            export or the complete new one.
        mirror_expert: copy the generalist into the domain expert first, so the export is a pretrained
            generalist with a mirrored expert, as stage 1 of the paper starts from.
    """

    def __init__(self, dirpath: str, mirror_expert: bool = True) -> None:
        self.dirpath = Path(dirpath)
        self.mirror_expert = mirror_expert

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        model = copy.deepcopy(pl_module.model).float().eval()
        if self.mirror_expert:
            model.mirror_expert()
        tmp = self.dirpath.with_name(self.dirpath.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        model.save_pretrained(tmp)
        old = self.dirpath.with_name(self.dirpath.name + ".old")
        if self.dirpath.exists():
            shutil.rmtree(old, ignore_errors=True)
            os.replace(self.dirpath, old)
        os.replace(tmp, self.dirpath)
        shutil.rmtree(old, ignore_errors=True)
        rank_zero_info(f"[ExportPretrained] step {trainer.global_step}: wrote {self.dirpath}")
