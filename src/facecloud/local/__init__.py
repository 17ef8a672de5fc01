"""Stage 5: local face motion (paper section 3), in the order the data flows.

search      the paper's density-adaptive "octree grids" (and a k-d tree) behind one interface
landmarks   eye and mouth corners and the lips from curvature discontinuities
fissure     ... read off the openings a scan shows (mouth, eyes)
partition   face regions from the landmarks; the constraints they put on the motion
patch       method "patch": coarse-to-fine local rigid patches (beyond the paper)
correct     the paper's correct corresponding points, steps 1-5
field       smoothing of the matched displacement field
landing     eq. 2 at t=1 landed on the target's surface, openings and holes
blanks      target points no source point covers join the frames (no blanks)
motion      local_motion: the stage's entry point, the methods' registry
"""

from facecloud.local.correct import Correspondences, correct_correspondences
from facecloud.local.landing import LocalMap, local_map
from facecloud.local.motion import METHODS, local_motion

__all__ = [
    "METHODS",
    "Correspondences",
    "LocalMap",
    "correct_correspondences",
    "local_map",
    "local_motion",
]
