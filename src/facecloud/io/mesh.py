"""Triangle meshes: the shared real face meshes, read as (vertices, triangles) arrays.

These are meshes, not point clouds: :func:`~facecloud.io.read` gives a
cloud of a PLY's vertices; :func:`load_mesh_ply` also keeps its triangles,
for scanning the mesh with :mod:`facecloud.synthetic`. Every problem raises
:class:`~facecloud.errors.FormatError` (an :class:`~facecloud.errors.InputError`)
naming the file.
"""

from __future__ import annotations

from os import PathLike

import numpy as np
from numpy.typing import NDArray

from facecloud.errors import FormatError, InputError

__all__ = ["load_ict", "load_mesh_ply"]


def load_mesh_ply(path: str | PathLike[str]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(vertices (V, 3) float64, triangles (F, 3) int64) of a triangle-mesh PLY (e.g. Spacetime Faces, mm).

    Units and frame are the file's. A file that is unreadable, has no
    ``vertex`` or ``face`` element, or faces that are not triangles:
    :class:`FormatError`.
    """
    from plyfile import PlyData

    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
        V = np.column_stack([np.asarray(v[k], dtype=np.float64) for k in ("x", "y", "z")])
        faces = ply["face"].data
        name = "vertex_indices" if "vertex_indices" in faces.dtype.names else "vertex_index"
        F = np.vstack(faces[name]).astype(np.int64)
    except (OSError, KeyError, ValueError) as exc:
        raise FormatError(f"not a readable triangle-mesh PLY ({exc})", path) from exc
    if F.ndim != 2 or F.shape[1] != 3:
        raise FormatError(f"faces must be triangles, got {F.shape[1:]} indices per face", path)
    return V, F


def load_ict(
    path: str | PathLike[str], expression: str | int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(vertices in mm, triangles) of the ICT-FaceKit face region npz, neutral or one expression.

    The file is in cm (scaled by 10 here), y up, the face looking toward +z:
    place it with :func:`facecloud.synthetic.pose_in_front` (``frame="y_up"``).
    ``expression`` is a name from the file's ``expression_names`` or an index.
    A file that is not such an npz (or an unknown name): :class:`FormatError`.
    """
    try:
        with np.load(path) as d:
            tri = d["triangles"].astype(np.int64)
            if expression is None:
                V = d["neutral"]
            else:
                names = [str(n) for n in d["expression_names"]]
                if isinstance(expression, str):
                    if expression not in names:
                        raise InputError(
                            f"expression {expression!r} not in expression_names {names}", path
                        )
                    expression = names.index(expression)
                V = d["expressions"][int(expression)]
    except (OSError, KeyError, ValueError) as exc:
        raise FormatError(f"not an ICT face-region npz ({exc})", path) from exc
    return 10.0 * np.asarray(V, dtype=np.float64), tri
