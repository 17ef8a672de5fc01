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
    """A triangle mesh from a PLY file (e.g. Spacetime Faces, mm).

    Parameters
    ----------
    path : path

    Returns
    -------
    vertices : (V, 3) float64
        In the file's unit and frame.
    triangles : (F, 3) int64
        Vertex indices.

    Raises
    ------
    FormatError
        The file is unreadable, has no ``vertex`` or ``face`` element, or faces that are not
        triangles.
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
    """The ICT-FaceKit face-region npz: the neutral face or one expression.

    Parameters
    ----------
    path : path
        An npz with ``triangles``, ``neutral``, ``expressions`` and ``expression_names``; in
        cm, y up, the face looking toward +z (place it with
        :func:`facecloud.synthetic.pose_in_front`, ``frame="y_up"``).
    expression : str or int, optional
        A name from ``expression_names``, or an index into ``expressions``; default the
        neutral face.

    Returns
    -------
    vertices : (V, 3) float64
        mm (the file's cm times 10), the file's frame.
    triangles : (F, 3) int64

    Raises
    ------
    FormatError
        Not such an npz, or an unknown expression name.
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
