"""Synthetic face scans with ground truth: a procedural face, a virtual range scanner, scan pairs.

The paper's data came from a Minolta VIVID 700 (200 x 200 range images, face at
1.5 m). This package imitates it so every later stage can be measured against
truth:

* the face (:mod:`~facecloud.synthetic.face`, :mod:`~facecloud.synthetic.shape`,
  :mod:`~facecloud.synthetic.topology`): :func:`face_mesh` builds a procedural
  face (mm) whose topology is identical for every :class:`Expression`: vertex
  ``i`` is the same skin point in every expression (ground-truth correspondence).
* the scanner (:mod:`~facecloud.synthetic.raster`,
  :mod:`~facecloud.synthetic.scanner`): :func:`render_range_image` rasterises
  any triangle mesh into a :class:`RenderBuffer` (vectorised numpy z-buffer,
  exact perspective-correct barycentrics); :func:`scan` turns it into a
  :class:`~facecloud.cloud.PointCloud` with noise, outliers and holes, keeping
  per-point ``face_index`` and ``barycentric`` so :func:`surface_points` can
  say where each scanned skin point is in ANY other expression of the same mesh.
* the ground truth (:mod:`~facecloud.synthetic.truth`): :func:`scan_pair` /
  :func:`scan_sequence` scan two (or more) expressions with random head
  motions between them and return the true correspondences both ways, the true
  rigid motion and which points the other scan can see (:class:`PairTruth`);
  :func:`write_truth` stores them. ``facecloud synth`` writes such scans and
  their truth to files.

Real meshes to scan are read by :func:`facecloud.io.load_mesh_ply` (Spacetime
Faces) and :func:`facecloud.io.load_ict` (ICT-FaceKit).

Frames and units
----------------
*Face frame* (the procedural mesh): millimetres, origin at the head centre
(the rotation centre for head motion), x toward the image right (the
subject's LEFT), y up, z out of the face toward the viewer; the nose tip is
at z ~ 120 mm.

*Camera frame*: OpenCV (x right, y down, z forward), sensor at the origin,
the face at z ~ 1.5 m looking toward -z. Every cloud :func:`scan` returns is
in its camera's frame (``camera.T_cloud_camera`` is the identity).

``T_camera_mesh`` is the rigid 4x4 transform that maps mesh-frame vertices
into the camera frame (``p_camera = R @ p_mesh + t``). For the procedural face
the default is :func:`default_face_pose`. For plain vertex arrays
:func:`render_range_image` and :func:`scan` default to the identity (the
vertices are camera coordinates), while :func:`scan_sequence` / :func:`scan_pair`
default to :func:`pose_in_front`, which centres the mesh 1.5 m in front of the
camera and turns origin-centred y-up models (ICT-FaceKit) to face it.

Landmark names use the subject's anatomy: ``eye_left_*`` is the subject's
left eye, which is at +x in the face frame (the image's right side).
"""

from facecloud.synthetic.face import EXPRESSIONS, Expression, FaceMesh, face_mesh
from facecloud.synthetic.raster import RenderBuffer, default_camera, render_range_image
from facecloud.synthetic.scanner import (
    default_face_pose,
    pose_in_front,
    scan,
    surface_points,
    true_normals,
)
from facecloud.synthetic.truth import (
    PairTruth,
    head_motion_transform,
    scan_pair,
    scan_sequence,
    write_truth,
)

__all__ = [
    "EXPRESSIONS",
    "Expression",
    "FaceMesh",
    "PairTruth",
    "RenderBuffer",
    "default_camera",
    "default_face_pose",
    "face_mesh",
    "head_motion_transform",
    "pose_in_front",
    "render_range_image",
    "scan",
    "scan_pair",
    "scan_sequence",
    "surface_points",
    "true_normals",
    "write_truth",
]
