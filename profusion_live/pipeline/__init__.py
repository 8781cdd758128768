"""Pipelines: offline reconstruction of a recorded sequence and the threaded live pipeline."""
from profusion_live.pipeline.reconstruct import Reconstruction, reconstruct, reconstruct_dataset, write_outputs

__all__ = ["Reconstruction", "reconstruct", "reconstruct_dataset", "write_outputs"]
