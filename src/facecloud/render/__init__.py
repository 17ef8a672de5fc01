"""Stage 7: rendering. Surfel splatting to images, animations (gif/mp4), a standalone HTML viewer.

* :func:`splat` — the EWA surfel splatting core on plain arrays (``splatting``).
* :func:`render` — one cloud to an ``(H, W, 3)`` uint8 image (CPU, headless, deterministic).
* :func:`render_overlay` — source red, target blue, a frame black (paper Figure 7).
* :func:`fit_camera` — the fixed view used for a cloud or a whole sequence.
* :class:`AnimationWriter`, :func:`write_animation`, :func:`write_image` — files.
* :func:`write_viewer` — one offline HTML file that plays the frames in WebGL;
  :func:`rig_viewer_html` — the page of an expression rig, one slider per expression.
* :func:`render_files`, :func:`view_files` — the ``render`` and ``view`` commands, settings
  from one :class:`~facecloud.config.RenderConfig`.
"""

from __future__ import annotations

from facecloud.render.animation import (
    AnimationWriter,
    read_sequence,
    render_files,
    write_animation,
    write_image,
)
from facecloud.render.camera import fit_camera, look_at
from facecloud.render.image import SKIN, fill_cracks, render, render_overlay, surfel_radii
from facecloud.render.splatting import coverage, splat
from facecloud.render.viewer import rig_viewer_html, view_files, viewer_html, write_viewer

__all__ = [
    "SKIN",
    "AnimationWriter",
    "coverage",
    "fill_cracks",
    "fit_camera",
    "look_at",
    "read_sequence",
    "render",
    "render_files",
    "render_overlay",
    "rig_viewer_html",
    "splat",
    "surfel_radii",
    "view_files",
    "viewer_html",
    "write_animation",
    "write_image",
    "write_viewer",
]
