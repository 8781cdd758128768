"""One error root for the whole package; the CLI turns these into one clear line and exit 1."""
from __future__ import annotations


class ProfusionError(Exception):
    """Root of every error profusion_live raises on purpose."""


class DatasetError(ProfusionError):
    """A dataset folder is missing, has an unknown layout or unreadable content."""


class CalibrationError(ProfusionError):
    """Intrinsics are missing, invalid (NaN, zero focal length) or inconsistent."""


class ConfigError(ProfusionError):
    """A configuration value is invalid, or the configured volume does not fit in memory."""


class RecordingError(ProfusionError):
    """A recording (MCAP) is missing, truncated or corrupt."""


class DeviceError(ProfusionError):
    """A camera could not be found, opened or read."""


class BackendError(ProfusionError):
    """The compute backend cannot run what was asked (e.g. --device cuda without a GPU or a CUDA build)."""


class OutputError(ProfusionError):
    """An output folder cannot be written, is locked by another run, or is not an output folder."""


class TrackingError(ProfusionError):
    """A run tracked too few of its frames to be a reconstruction (its outputs are still written)."""
