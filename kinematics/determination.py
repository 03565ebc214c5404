"""How well the markers determine each joint of a fitted trajectory.

For every frame, the Gauss-Newton covariance of the joint values is ``s^2 (J^T J)^+``, with ``J``
the Jacobian of the visible markers' positions and ``s`` the trial's residual per coordinate;
its diagonal gives each joint's standard error in that frame (infinite where no visible marker
moves the joint, large where markers leave a combination of joints free: a hip's rotation
about the femur seen by the knee and ankle alone, a digit with one marker for two joints).
A joint is *determined* when its median standard error over the fitted frames is at most
``max_error`` (radians, or length units for a prismatic joint) and some marker sees it in at
least half of them.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .continuity import joint_marker_mask

__all__ = ["MAX_ERROR", "JointDetermination", "determine_joints", "frame_standard_errors", "residual_variance"]

#: median standard error (radians) above which a joint counts as not determined: 5 degrees
MAX_ERROR = math.radians(5.0)


@dataclass
class JointDetermination:
    """What the markers say about one joint over a trial.

    Attributes:
        markers: the markers whose points the joint moves.
        seen_fraction: fraction of the fitted frames where one of them is visible.
        residual: median residual (data units) of those markers.
        spread: standard deviation of the joint's value over the fitted frames.
        standard_error: median over the fitted frames of its Gauss-Newton standard error
            (``inf`` where no marker sees it in most frames).
        determined: see the module docstring.
    """

    markers: list[str]
    seen_fraction: float
    residual: float | None
    spread: float
    standard_error: float
    determined: bool

    def as_dict(self) -> dict:
        out = asdict(self)
        out["standard_error"] = None if not math.isfinite(self.standard_error) else self.standard_error
        return out


def residual_variance(residuals: torch.Tensor) -> float:
    """The residual variance per coordinate of a fit's marker residuals ``(T, P)`` (NaN: missing)."""
    seen = residuals[torch.isfinite(residuals)]
    return float((seen ** 2).mean() / 3.0) if seen.numel() else 0.0


def frame_standard_errors(tree, q: torch.Tensor, visible: torch.Tensor, pidx: torch.Tensor,
                          sigma2: float) -> torch.Tensor:
    """``(N, J)`` Gauss-Newton standard errors of the joint values ``q (N, J)`` in each frame, from
    the markers ``visible (N, P)`` there (on the points ``pidx``) and the residual variance per
    coordinate ``sigma2``; ``inf`` for a joint no visible marker moves."""
    dtype = q.dtype
    mask = joint_marker_mask(tree, pidx)
    _, jac = tree.point_jacobian(q, pidx)  # (N, P, 3, J)
    jw = (jac * visible.to(dtype)[..., None, None]).flatten(1, 2)  # (N, 3P, J)
    hessian = jw.transpose(1, 2) @ jw
    observed = (visible.to(torch.float64) @ mask.to(torch.float64)) > 0  # (N, J)
    # joints no visible marker moves are cut out (an identity block), the rest normalised to unit
    # diagonal; a combination the markers leave free then shows as a tiny eigenvalue
    scale = torch.where(observed, hessian.diagonal(dim1=-2, dim2=-1).clamp_min(1e-300).sqrt(),
                        torch.ones_like(observed, dtype=dtype))
    keep = observed.to(dtype)
    normed = hessian / (scale.unsqueeze(-1) * scale.unsqueeze(-2)) * keep.unsqueeze(-1) * keep.unsqueeze(-2)
    normed = normed + torch.diag_embed(1.0 - keep)
    values, vectors = torch.linalg.eigh(normed)
    inverse_values = 1.0 / values.clamp_min(1e-12)  # (a ridge at 1e-12: "free" reads as 1e6 times the noise)
    variance = (vectors ** 2 * inverse_values.unsqueeze(-2)).sum(-1) / scale ** 2  # diag of the inverse
    return torch.where(observed, torch.sqrt(sigma2 * variance), torch.full_like(variance, math.inf))


def determine_joints(tree, angles: torch.Tensor, markers: torch.Tensor, points, marker_names,
                     residuals: torch.Tensor, *, max_error: float = MAX_ERROR) -> dict[str, JointDetermination]:
    """``{joint: JointDetermination}`` of a fitted trajectory.

    Args:
        tree: the skeleton.
        angles: ``(T, J)`` fitted joint values (NaN rows: not fitted).
        markers: ``(T, P, 3)`` the markers (NaN: missing); ``points`` their ``P`` tree points and
            ``marker_names`` their names.
        residuals: ``(T, P)`` marker residuals of the fit (NaN where missing).
        max_error: the standard error below which a joint is determined.
    """
    device = angles.device
    pidx = torch.tensor([tree.point_index(p) for p in points], dtype=torch.long, device=device)
    mask = joint_marker_mask(tree, pidx)  # (P, J)
    fitted = torch.isfinite(angles).all(-1)
    rows = torch.nonzero(fitted).flatten()
    q = angles[rows]
    visible = torch.isfinite(markers[rows]).all(-1)  # (N, P)
    observed = (visible.to(torch.float64) @ mask.to(torch.float64)) > 0  # (N, J)
    res = residuals[rows]
    error = frame_standard_errors(tree, q, visible, pidx, residual_variance(res))
    out = {}
    angles_np = q.detach().cpu().numpy()
    for j, name in enumerate(tree.joint_names):
        used = mask[:, j].cpu().numpy()
        names = [n for n, u in zip(marker_names, used) if u]
        seen = float(observed[:, j].to(torch.float64).mean()) if len(rows) else 0.0
        col = res[:, torch.as_tensor(used, device=device)] if used.any() else res[:, :0]
        col = col[torch.isfinite(col)]
        median_error = float(torch.median(error[:, j])) if len(rows) else math.inf
        out[name] = JointDetermination(
            markers=names, seen_fraction=seen,
            residual=float(col.median()) if col.numel() else None,
            spread=float(np.std(angles_np[:, j])) if len(rows) else 0.0,
            standard_error=median_error,
            determined=bool(median_error <= max_error and seen >= 0.5),
        )
    return out
