"""facecloud: 3D facial-expression animation straight from point clouds.

The pipeline, one module per stage, in the order data flows::

    io            read scans: range image + colour + intrinsics, or a cloud file
    preprocess    outliers, uniform density, unreliable boundaries
    normals       local plane fitting (Hoppe 1992), consistent orientation
    registration  global face motion: point-to-plane ICP, Cholesky (paper eq. 1)
    local         local face motion: landmarks, face partition, correct corresponding points
    interpolation RBF-weighted morph of position, normal, colour (paper eq. 2, 3)
    segment       the frames between two keyframes: eq. 2 over time, the rigid motion
    results       what the pipeline returns: a match, an animation (frame at any t)
    render        surfel splatting, animations, HTML viewer
    rig           new expressions as linear mixes of captured ones (beyond the paper)

``pipeline`` composes them (``keyframe``: a prepared keyframe; ``global_motion``: stage 4
from a config; ``pair``: one keyframe pair's segment) with the settings of ``config`` (``checks``: what it refuses
of its inputs); ``cli`` is the ``facecloud`` command. Beside the pipeline: ``synthetic`` (a procedural face scanned by a simulated
sensor, with exact truth: tests, benchmarks, ``demo``) and ``batch`` (many morphs on Dask).
"""

from __future__ import annotations

import importlib
from typing import Any

from facecloud.errors import (
    DegenerateError,
    FaceCloudError,
    FormatError,
    InputError,
)

# the public names that need numpy, imported on first use: `import facecloud` stays
# light, and the command can set up numpy's environment before numpy loads (cli.main)
_LAZY = {
    "Camera": "facecloud.cloud",
    "PointCloud": "facecloud.cloud",
    "read": "facecloud.io",
    "write": "facecloud.io",
    "read_range_image": "facecloud.io",
    "estimate_normals": "facecloud.normals",
    "preprocess": "facecloud.preprocess",
    "align": "facecloud.registration",
    "match": "facecloud.pipeline",
    "morph": "facecloud.pipeline",
    "Rig": "facecloud.rig",
}


_PACKAGES = ("render",)
"""stage packages ``facecloud.<name>`` gives without an import (``facecloud.render.render(cloud)``)"""


def _package_version() -> str:
    # importlib.metadata takes ~40 ms to import: only when the version is asked for
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("facecloud")
    except PackageNotFoundError:  # running from a source tree without install
        return "0.0.0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":
        globals()["__version__"] = value = _package_version()
        return value
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name in _PACKAGES:  # a stage package by attribute, without importing it first
        return importlib.import_module(f"facecloud.{name}")
    raise AttributeError(f"module 'facecloud' has no attribute {name!r}")


__all__ = [
    "DegenerateError",
    "FaceCloudError",
    "FormatError",
    "InputError",
    "__version__",
    *_LAZY,
]
