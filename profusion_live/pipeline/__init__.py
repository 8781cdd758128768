"""Pipelines: offline reconstruction of a recorded sequence (and, later, the threaded live pipeline)."""
from profusion_live.pipeline.reconstruct import reconstruct, write_outputs

__all__ = ["reconstruct", "write_outputs"]
