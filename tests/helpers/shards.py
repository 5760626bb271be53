"""Shard sets the data tests (tests/test_data*.py) write and read back raw."""

import os

import webdataset as wds

from motvla.data import load_manifest, write_shards
from motvla.data.formats import VQA_FORMAT
from motvla.data.procedural import procedural_sample


def write_procedural_set(path, n=64, per_shard=8, split="train", size=32):
    """``n`` procedural VQA samples of ``split`` at ``size`` px as shards of ``per_shard`` under ``path`` (named
    ``p-<split>-*``); returns the manifest."""
    make = lambda i: procedural_sample(i, split=split, image_size=size)  # noqa: E731
    return write_shards(
        path, make, n, fmt=VQA_FORMAT, prefix=f"p-{split}", samples_per_shard=per_shard, progress=False
    )


def raw_samples(path):
    """Every sample of the shard set at ``path`` as webdataset reads it (a dict of members, undecoded), in order."""
    urls = [os.path.join(path, s["name"]) for s in load_manifest(path)["shards"]]
    return list(wds.DataPipeline(wds.SimpleShardList(urls), wds.tarfile_to_samples()))
