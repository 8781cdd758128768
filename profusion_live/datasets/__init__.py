"""Dataset readers: TUM RGB-D, ETH3D SLAM, 7-Scenes, FastCaMo-Synth, Femto Bolt folders, TUM keyframes.

``open_dataset(path)`` detects the layout, indexes the frames (lazily: images are decoded while
iterating) and returns a :class:`Dataset` that yields :class:`~profusion_live.frame.RGBDFrame` s
(depth float32 metres, colour uint8 RGB, ground-truth pose where the dataset has one).
"""
from profusion_live.datasets.base import Dataset, DatasetArgumentError, FrameRecord, select_indices
from profusion_live.datasets.registry import LAYOUTS, detect_layout, open_dataset
from profusion_live.datasets.tum import associate, read_tum_trajectory

__all__ = [
    "Dataset", "DatasetArgumentError", "FrameRecord", "LAYOUTS", "associate", "detect_layout",
    "open_dataset", "read_tum_trajectory", "select_indices",
]
