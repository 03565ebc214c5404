"""OpenCV's lens distortion model (``k1, k2, p1, p2, k3``), written once.

Plain arithmetic, with no OpenCV, numpy or torch calls, so that the one formula serves capture's
cameras, calibration and correspondence (numpy arrays) and the tracker's differentiable camera model
(torch tensors, :mod:`torch_gpdm.app.measurement`).
"""

from __future__ import annotations

__all__ = ["distort"]


def distort(x, y, k1, k2, p1, p2, k3):
    """OpenCV's lens distortion of normalized image coordinates ``x, y`` (``x = X / Z``) with the
    coefficients ``k1, k2, p1, p2, k3`` (each broadcasting against ``x``): ``(xd, yd)``, as
    ``cv2.projectPoints`` computes it."""
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return xd, yd
