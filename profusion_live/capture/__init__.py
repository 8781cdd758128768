"""Live cameras and recordings: one :class:`RGBDSource` protocol, MCAP recorder, replay and recovery.

Backends (each imports its vendor binding lazily): Orbbec SDK v2 (``pyorbbecsdk``), OpenNI2
(``openni``), V4L2 colour via OpenCV, and replays of MCAP recordings or dataset folders.
"""
from profusion_live.capture.source import RGBDSource, SourceMetadata, make_frame

__all__ = ["RGBDSource", "SourceMetadata", "make_frame", "open_source", "DatasetSource", "McapDataset",
           "open_recording", "recover", "convert_dataset", "record", "Recorder"]


def __getattr__(name: str):  # lazy: importing the package must not import mcap, cv2 or vendor SDKs
    if name in ("DatasetSource", "McapDataset", "open_recording"):
        from profusion_live.capture import replay
        return getattr(replay, name)
    if name == "recover":
        from profusion_live.capture.mcap_io import recover
        return recover
    if name == "convert_dataset":
        from profusion_live.capture.convert import convert_dataset
        return convert_dataset
    if name in ("record", "Recorder"):
        from profusion_live.capture import recorder
        return getattr(recorder, name)
    if name == "open_source":
        from profusion_live.capture.backends import open_source
        return open_source
    raise AttributeError(name)
