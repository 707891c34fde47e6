"""Input and output: recorded traverses (rosbag2/MCAP), GeoTIFF terrain, data-source registry."""

from arcticnav.io.bag import Traverse, TraverseWriter, ground_truth, open_traverse, recover_traverse
from arcticnav.io.sources import SOURCES, FrameSource, open_source

__all__ = [
    "SOURCES",
    "FrameSource",
    "Traverse",
    "TraverseWriter",
    "ground_truth",
    "open_source",
    "open_traverse",
    "recover_traverse",
]
