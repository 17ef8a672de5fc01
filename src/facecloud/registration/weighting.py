"""The rigid-region weighting of the fine ICP stage: narrow kernel, wide kernel, border weighting.

Each multiplies the residual kernel's weights of the sample's pairs by a
factor in [0, 1] that is low where the skin moved: Tukey kernels on the
point-to-plane residual *averaged over a neighbourhood* (scanner noise
averages away, an expression's smooth displacement does not), with scales
from the ``rigid_quantile`` quantile of those averages (:func:`robust_scale`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from facecloud.config import RegistrationConfig
from facecloud.registration.sampling import Source, WidePatches
from facecloud.registration.system import TUKEY_C, linear_quantile, robust_scale, robust_weights

__all__ = ["rigid_weights"]


def rigid_weights(
    src: Source,
    r: NDArray[np.float64],
    ok: NDArray[np.bool_],
    w: NDArray[np.float64],
    spacing: float,
    cfg: RegistrationConfig,
) -> NDArray[np.float64] | None:
    """Multiply the weights ``w`` (m,) of the ``ok`` pairs, in place, by the rigid weighting.

    Applies the narrow kernel (``smoothing_k`` neighbours, ``rigid_width``), then, when
    ``src`` has wide patches, the wide kernel (``rigid_wide_width``, floored at
    ``rigid_wide_floor``) and the border weighting (``rigid_wide_border_floor``; 1 = off).

    Parameters
    ----------
    src : Source
        The ICP's source sample, ``m`` points.
    r : (m,) float64
        The point-to-plane residuals of its pairs (cloud unit).
    ok : (m,) bool
        The pairs that count.
    w : (m,) float64
        The residual kernel's weights; the ``ok`` entries are multiplied in place.
    spacing : float
        The target's median spacing.
    cfg : RegistrationConfig
        The kernels' settings.

    Returns
    -------
    (m,) float64 or None
        A copy of the weights after the narrow kernel alone when the wide kernel was
        applied (the fallback when the wide one leaves a motion free), else None.
    """
    # kernel on neighbour-averaged residuals: noise averages out, skin motion does not
    rv = np.where(ok, r, 0.0)
    w[ok] *= _narrow(rv, ok, src.smooth_nb, spacing, cfg)
    if src.wide is None:
        return None
    w_narrow = w.copy()
    # the same over ~8x wider patches: their averages see motions below the noise of
    # the small ones (the eyes and cheeks near a jaw that opens); floored, so that
    # they cannot take all the weight off a region and leave a motion unconstrained
    w[ok] *= _wide(rv, ok, src.wide, spacing, cfg)
    if cfg.rigid_wide_border_floor < 1.0:
        w[ok] *= _border(w_narrow, ok, src.wide, cfg.rigid_wide_border_floor)
    return w_narrow


def _narrow(
    rv: NDArray[np.float64],
    ok: NDArray[np.bool_],
    nb: NDArray[np.intp],
    spacing: float,
    cfg: RegistrationConfig,
) -> NDArray[np.float64]:
    """Tukey weights of the ``ok`` points' mean residual over their ``nb`` sample neighbours."""
    cnt = ok[nb].sum(axis=1)
    rs = rv[nb].sum(axis=1) / np.maximum(cnt, 1)
    sigma = robust_scale(rs[ok], spacing, cfg.rigid_quantile)
    return robust_weights(rs[ok], "tukey", sigma * cfg.rigid_width / TUKEY_C)


def _wide(
    rv: NDArray[np.float64],
    ok: NDArray[np.bool_],
    wide: WidePatches,
    spacing: float,
    cfg: RegistrationConfig,
) -> NDArray[np.float64]:
    """Floored Tukey weights of the ``ok`` points' blended wide-patch mean residual."""
    rw = wide.average(rv, ok)
    sw = robust_scale(rw[ok], spacing, cfg.rigid_quantile) * cfg.rigid_wide_width
    fl = cfg.rigid_wide_floor
    return fl + (1.0 - fl) * robust_weights(rw[ok], "tukey", sw / TUKEY_C)


def _border(
    w_narrow: NDArray[np.float64], ok: NDArray[np.bool_], wide: WidePatches, floor: float
) -> NDArray[np.float64]:
    """The ``ok`` points' share of the narrow weight left in their wide patches, over its 90th percentile, clipped to [floor, 1]."""
    # skin bordering what moved: 1 amid still skin, low next to a moving jaw
    share = wide.average(np.where(ok, w_narrow, 0.0), ok)[ok]
    ref = max(linear_quantile(share, 0.9), 1e-12)
    return np.clip(share / ref, floor, 1.0)
