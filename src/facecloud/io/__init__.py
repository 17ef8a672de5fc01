"""Acquisition: point cloud files, range images, and what is in them.

``read(path)`` dispatches on the extension (PLY, PCD, OBJ, XYZ/TXT, NPY/NPZ,
depth images, scan descriptors); ``write(cloud, path)`` writes PLY, PCD, NPZ
or XYZ; ``read_range_image`` / ``from_depth`` backproject depth images and
``write_range_image`` writes a scan as one; ``load_mesh_ply`` / ``load_ict``
read triangle meshes (vertices and triangles, not clouds);
``describe`` summarises a cloud for ``facecloud info``; ``write_match``,
``write_frames`` and ``write_morph`` (an animation's frames, as they are made) write
the pipeline's results, and :func:`facecloud.io.morph_folder.read_animation` reads a
morph folder back (imported on use: it needs the motion stages). Every problem with an
input raises :class:`~facecloud.errors.InputError` (``FormatError`` for
corrupt or lying files) with a message that names the file.
"""

from facecloud.io.formats import READ_EXTENSIONS, WRITE_EXTENSIONS, read, write
from facecloud.io.mesh import load_ict, load_mesh_ply
from facecloud.io.outputs import (
    FrameWriter,
    check_frame_folder,
    write_frames,
    write_match,
    write_morph,
)
from facecloud.io.rangeimage import (
    find_siblings,
    from_depth,
    read_range_image,
    read_scan,
    write_range_image,
)
from facecloud.io.summary import describe

__all__ = [
    "READ_EXTENSIONS",
    "WRITE_EXTENSIONS",
    "FrameWriter",
    "check_frame_folder",
    "describe",
    "find_siblings",
    "from_depth",
    "load_ict",
    "load_mesh_ply",
    "read",
    "read_range_image",
    "read_scan",
    "write",
    "write_frames",
    "write_match",
    "write_morph",
    "write_range_image",
]
