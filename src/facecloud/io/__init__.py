"""Acquisition: point cloud files, range images, and what is in them.

``read(path)`` dispatches on the extension (PLY, PCD, OBJ, XYZ/TXT, NPY/NPZ,
depth images, scan descriptors); ``write(cloud, path)`` writes PLY, PCD, NPZ
or XYZ; ``read_range_image`` / ``from_depth`` backproject depth images;
``describe`` summarises a cloud for ``facecloud info``; ``write_match`` and
``write_frames`` write the pipeline's results. Every problem with an
input raises :class:`~facecloud.errors.InputError` (``FormatError`` for
corrupt or lying files) with a message that names the file.
"""

from facecloud.io.formats import READ_EXTENSIONS, WRITE_EXTENSIONS, read, write
from facecloud.io.outputs import write_frames, write_match
from facecloud.io.rangeimage import (
    find_siblings,
    from_depth,
    load_intrinsics,
    read_range_image,
    read_scan,
)
from facecloud.io.summary import describe

__all__ = [
    "READ_EXTENSIONS",
    "WRITE_EXTENSIONS",
    "describe",
    "find_siblings",
    "from_depth",
    "load_intrinsics",
    "read",
    "read_range_image",
    "read_scan",
    "write",
    "write_frames",
    "write_match",
]
