"""motvla: train, evaluate and deploy the MoTVLA vision-language-action model."""

from motvla.model import CheckpointError, MoTVLA, MoTVLAConfig, VisionConfig, preset

__version__ = "0.1.0"
__all__ = ["CheckpointError", "MoTVLA", "MoTVLAConfig", "VisionConfig", "__version__", "preset"]
