"""Input and output: recorded traverses (rosbag2/MCAP), image folders, GeoTIFF, trajectories."""

from arcticnav.io.bag import Traverse, TraverseWriter, ground_truth, open_traverse, recover_traverse

__all__ = ["Traverse", "TraverseWriter", "ground_truth", "open_traverse", "recover_traverse"]
