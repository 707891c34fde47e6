"""Data sources: anything that yields :class:`~arcticnav.types.Frame` in time order.

Every reader of recorded data meets :class:`FrameSource` and is registered in :data:`SOURCES`; the
stack (``pipeline.py``) opens data only through :func:`open_source`. Today: ROS 2 bags (simulated and
real traverses); image folders with GPX/NMEA/CSV are to follow (DESIGN.md, ``io/folders.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Protocol, runtime_checkable

from arcticnav.io.bag import open_traverse
from arcticnav.types import Frame


@runtime_checkable
class FrameSource(Protocol):
    """An iterable of frames with synchronized sensor messages."""

    def __iter__(self) -> Iterator[Frame]: ...


def _is_bag(path: Path) -> bool:
    return (path / "bag" / "metadata.yaml").exists() or (path / "metadata.yaml").exists()


#: name -> (detector, opener)
SOURCES: dict[str, tuple[Callable[[Path], bool], Callable[[Path], FrameSource]]] = {
    "rosbag2": (_is_bag, open_traverse),
}


def open_source(path: str | Path) -> FrameSource:
    """Open recorded data with the first registered source that recognises ``path``."""
    path = Path(path)
    for detect, opener in SOURCES.values():
        if detect(path):
            return opener(path)
    raise ValueError(f"{path}: not a recognised data source; expected one of {sorted(SOURCES)}")
