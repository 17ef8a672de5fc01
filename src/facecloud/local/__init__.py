"""Stage 5: local face motion (paper section 3), in the order the data flows.

context     one pair's shared facts: each keyframe's cloud, graph, index, spacing, landmarks
search      the paper's density-adaptive "octree grids" (and a k-d tree) behind one interface
landmarks   eye and mouth corners and the lips from curvature discontinuities
fissure     ... read off the openings a scan shows (mouth, eyes)
colour      ... from colour: MediaPipe's face mesh lifted to 3D (optional extra)
pairing     a keyframe pair's landmarks (colour, file) and the rigid start they give
partition   face regions from the landmarks; the constraints they put on the motion
patch       method "patch": coarse-to-fine local rigid patches (beyond the paper)
correct     the paper's correct corresponding points, steps 1-5
field       smoothing of the matched displacement field
landing     eq. 2 at t=1 landed on the target's surface, openings and holes
blanks      target points no source point covers join the frames (no blanks)
crossfade   the cross-fade's swap times: which scan shows each place, and when
motion      local_motion: the stage's entry point, the methods' registry

The motion stages work in the source's head frame (the global motion of eq. 1
removed), the landmark detectors in the scanned cloud's frame; each function's
contract names its frame. Lengths are in the clouds' unit (mm for the shipped
scanners; the landmark thresholds assume mm).
"""

from facecloud.local.context import Pair, Side
from facecloud.local.correct import Correspondences, correct_correspondences
from facecloud.local.landing import LocalMap, local_map
from facecloud.local.motion import METHODS, local_motion

__all__ = [
    "METHODS",
    "Correspondences",
    "LocalMap",
    "Pair",
    "Side",
    "correct_correspondences",
    "local_map",
    "local_motion",
]
