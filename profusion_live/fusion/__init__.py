"""TSDF volume (8^3-bricked dense storage), block-sparse integration, mesh extraction."""
from profusion_live.fusion.volume import TSDFVolume, volume_memory_bytes

__all__ = ["TSDFVolume", "volume_memory_bytes"]
