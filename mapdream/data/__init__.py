"""Training data on disk: step-level samples from oracle and DAgger rollouts (GL-free)."""

from mapdream.data.samples import (
    FORMAT,
    MANIFEST,
    READABLE_FORMATS,
    Rollout,
    SampleShards,
    Shard,
    ShardWriter,
    StepSampleDataset,
    read_manifest,
)

__all__ = [
    "FORMAT",
    "MANIFEST",
    "READABLE_FORMATS",
    "Rollout",
    "SampleShards",
    "Shard",
    "ShardWriter",
    "StepSampleDataset",
    "read_manifest",
]
