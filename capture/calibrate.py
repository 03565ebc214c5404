"""Calibration from board views: intrinsics per camera, then the rig's extrinsics.

Extrinsics, in three steps:

1. every view with enough corners gives the board's pose in that camera (planar PnP, IPPE, both
   solutions tried, Levenberg-Marquardt refined);
2. pairwise initialisation: for every camera pair that saw the board in the same frames, each
   shared frame proposes a relative pose and the one that best transfers the board into the other
   frames is kept; a maximum spanning tree (by shared frames) from the reference camera chains the
   pairs into one rig;
3. bundle adjustment over all cameras and all board poses at once (the board is rigid and of known
   size), minimising reprojection error with a robust loss (``scipy.optimize.least_squares`` with a
   sparse Jacobian), then once more without the outlying corners.

The world frame is the reference camera's. ``compare_rigs`` aligns two rigs (similarity transform)
and reports per-camera rotation angles and centre distances.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field

import cv2
import numpy as np

from .boards import Board, BoardDetections, Checkerboard
from .cameras import Camera, CameraRig, project_points, rodrigues, rotation_angle_deg, rotation_vector
from .distortion import distort
from .errors import CalibrationError

log = logging.getLogger(__name__)

__all__ = ["ExtrinsicCalibration", "board_pose", "calibrate_extrinsics", "calibrate_intrinsics", "compare_rigs"]


def _spread_ok(board: Board, ids) -> bool:
    """True when the corners span two dimensions (not all on one line)."""
    pts = board.object_points(ids)[:, :2]
    if len(pts) < 4:
        return False
    s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    return s[-1] > 0.25 * board.square


@dataclass
class ViewPose:
    """Board -> camera pose of one view: ``x_cam = R @ X_board + t``; ``rms`` in pixels."""

    R: np.ndarray
    t: np.ndarray
    rms: float
    n: int


def board_pose(board: Board, ids, corners, camera: Camera, min_corners: int = 6) -> ViewPose | None:
    """The board's pose in ``camera`` from one detection, or ``None`` if it cannot be trusted."""
    ids = np.asarray(ids)
    if len(ids) < min_corners or not _spread_ok(board, ids):
        return None
    obj = board.object_points(ids)
    img = np.asarray(corners, dtype=np.float64)
    try:
        count, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, camera.matrix, camera.distortions,
                                                     flags=cv2.SOLVEPNP_IPPE)
    except cv2.error:
        return None
    best = None
    for rvec, tvec in zip(rvecs[:count], tvecs[:count]):
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.matrix, camera.distortions, rvec.copy(), tvec.copy())
        R = rodrigues(rvec.reshape(3))
        proj = project_points(obj, camera.matrix, camera.distortions, R, tvec.reshape(3))
        rms = float(np.sqrt(np.nanmean(np.sum((proj - img) ** 2, axis=1))))
        if np.isfinite(rms) and (best is None or rms < best.rms):
            best = ViewPose(R, tvec.reshape(3).copy(), rms, len(ids))
    return best


def calibrate_intrinsics(detections: dict, board: Board, size, *, name: str = "cam", max_views: int = 40,
                         min_corners: int = 6, flags: int = 0) -> tuple[Camera, float]:
    """Intrinsics (K and 5 distortions) of one camera from its board detections.

    Args:
        detections: ``{frame: (ids (n,), pixels (n, 2))}``.
        board: the board.
        size: ``(width, height)``.
        max_views: at most this many views (evenly spaced) go into ``cv2.calibrateCamera``.
    Returns:
        the camera (at the origin) and the RMS reprojection error in pixels.
    """
    views = [(f, ids, xy) for f, (ids, xy) in sorted(detections.items())
             if len(ids) >= min_corners and _spread_ok(board, ids)]
    if len(views) < 3:
        raise CalibrationError(f"camera {name}: {len(views)} usable board views (>= {min_corners} corners, "
                               "not collinear); intrinsics need at least 3, better 10 or more")
    if len(views) > max_views:
        views = [views[i] for i in np.linspace(0, len(views) - 1, max_views).round().astype(int)]
    obj = [board.object_points(ids).astype(np.float32) for _, ids, _ in views]
    img = [xy.astype(np.float32).reshape(-1, 1, 2) for _, _, xy in views]
    rms, K, dist, _, _ = cv2.calibrateCamera(obj, img, tuple(int(v) for v in size), None, None, flags=flags)
    return Camera(name=name, size=size, matrix=K, distortions=dist.ravel()[:5]), float(rms)


@dataclass
class ExtrinsicCalibration:
    """Result of ``calibrate_extrinsics``.

    Attributes:
        rig: the calibrated rig (world = the reference camera's frame).
        board_poses: ``{frame: (R, t)}`` board -> world.
        report: per-camera reprojection statistics, the pair graph, costs, outliers.
        residuals: ``(O,)`` reprojection error (px) of every corner observation used last.
    """

    rig: CameraRig
    board_poses: dict
    report: dict
    residuals: np.ndarray = field(default_factory=lambda: np.zeros(0))
    views_per_frame: dict = field(default_factory=dict)

    def rig_in_board_frame(self, frame: int | None = None) -> CameraRig:
        """The rig with the world frame moved onto the board as placed in ``frame`` (default: the
        frame seen by the most cameras, the earliest of those): the board's corner 0 at the origin,
        its plane z = 0."""
        if not self.board_poses:
            raise CalibrationError("the calibration holds no board poses")
        if frame is None:
            frame = max(sorted(self.board_poses), key=lambda f: self.views_per_frame.get(f, 0))
        if frame not in self.board_poses:
            raise CalibrationError(f"frame {frame} has no board pose; frames: {sorted(self.board_poses)}")
        R, t = self.board_poses[frame]
        return self.rig.transformed(rotation=R.T, translation=-R.T @ t)


def _relative_candidates(poses_a: dict, poses_b: dict, shared: list[int], board, ids_a, cam_a, max_candidates=40,
                         max_scoring=80):
    """Best ``(R, t)`` taking cam-b coordinates to cam-a coordinates, and its median transfer error (px)."""
    cands = shared if len(shared) <= max_candidates else [
        shared[i] for i in np.linspace(0, len(shared) - 1, max_candidates).round().astype(int)]
    scoring = shared if len(shared) <= max_scoring else [
        shared[i] for i in np.linspace(0, len(shared) - 1, max_scoring).round().astype(int)]
    best = (None, np.inf)
    for f in cands:
        pa, pb = poses_a[f], poses_b[f]
        R = pa.R @ pb.R.T
        t = pa.t - R @ pb.t
        errors = []
        for g in scoring:
            pg = poses_b[g]
            ids, xy = ids_a[g]
            proj = project_points(board.object_points(ids), cam_a.matrix, cam_a.distortions, R @ pg.R, R @ pg.t + t)
            errors.append(np.linalg.norm(proj - xy, axis=1))
        score = float(np.nanmedian(np.concatenate(errors)))
        if score < best[1]:
            best = ((R, t), score)
    return best


def _project_obs(Xc, fx, fy, cx, cy, skew, dist):
    z = Xc[:, 2]
    x, y = Xc[:, 0] / z, Xc[:, 1] / z
    k1, k2, p1, p2, k3 = dist.T
    xd, yd = distort(x, y, k1, k2, p1, p2, k3)
    return np.stack([fx * xd + skew * yd + cx, fy * yd + cy], axis=1)


def calibrate_extrinsics(rig: CameraRig, detections, board: Board, *, reference: str | None = None,
                         min_corners: int = 6, max_view_rms: float = 5.0, loss: str = "soft_l1",
                         f_scale: float = 1.0, outlier_px: float | None = None, max_frames: int | None = None
                         ) -> ExtrinsicCalibration:
    """Extrinsics of every camera in ``rig`` (whose intrinsics are used as given).

    Args:
        rig: cameras with intrinsics; their extrinsics are ignored.
        detections: ``BoardDetections`` or ``{camera: {frame: (ids, pixels)}}``; frame numbers are
            synchronized across cameras.
        board: the board seen.
        reference: camera whose frame becomes the world (default: the best-connected camera).
        min_corners: views with fewer corners are not used.
        max_view_rms: views whose own PnP fit is worse than this (px) are dropped.
        loss, f_scale: robust loss of the bundle adjustment (``scipy.optimize.least_squares``).
        outlier_px: corners reprojecting worse than this after the first adjustment are dropped
            before the second (default ``max(4, 6 * median)``).
        max_frames: use at most this many frames (evenly spaced among those seen by >= 2 cameras).
    """
    from scipy.optimize import least_squares
    from scipy.sparse import coo_matrix

    data = detections.data if isinstance(detections, BoardDetections) else detections
    names = rig.names
    if isinstance(board, Checkerboard):
        warnings.warn("a checkerboard has no orientation marks: two cameras may number its corners in "
                      "opposite orders (a 180 degree turn), which wrecks the extrinsics; use a ChArUco board "
                      "for the rig and keep checkerboards for intrinsics", stacklevel=2)
    missing = [n for n in names if n not in data]
    if missing:
        raise CalibrationError(f"no board detections for camera(s) {missing}")
    # 1. board pose in every usable view
    poses: dict[str, dict[int, ViewPose]] = {}
    for name in names:
        cam = rig[name]
        poses[name] = {}
        for frame, (ids, xy) in data[name].items():
            pose = board_pose(board, ids, xy, cam, min_corners)
            if pose is not None and pose.rms <= max_view_rms:
                poses[name][frame] = pose
    # 2. pairwise relative poses and the spanning tree
    shared = {(a, b): sorted(set(poses[a]) & set(poses[b])) for i, a in enumerate(names) for b in names[i + 1:]}
    links = {key: len(v) for key, v in shared.items()}
    degree = {n: sum(v for (a, b), v in links.items() if n in (a, b)) for n in names}
    if reference is None:
        reference = max(names, key=lambda n: degree[n])
    elif reference not in names:
        raise CalibrationError(f"reference camera {reference!r} is not in the rig ({', '.join(names)})")
    R_world = {reference: np.eye(3)}
    t_world = {reference: np.zeros(3)}
    edges = []
    while len(R_world) < len(names):
        best = None
        for (a, b), frames in shared.items():
            if (a in R_world) == (b in R_world) or len(frames) < 1:
                continue
            if best is None or len(frames) > len(shared[best]):
                best = (a, b)
        if best is None:
            unlinked = [n for n in names if n not in R_world]
            raise CalibrationError(
                f"camera(s) {unlinked} never saw the board in the same frame as the calibrated camera(s) "
                f"{sorted(R_world)} (views per camera: { {n: len(poses[n]) for n in names} }); record frames "
                "where the board is visible to both")
        a, b = best
        parent, child = (a, b) if a in R_world else (b, a)
        (R_cp, t_cp), score = _relative_candidates(poses[child], poses[parent], shared[best], board,
                                                   data[child], rig[child])
        R_world[child] = R_cp @ R_world[parent]
        t_world[child] = R_cp @ t_world[parent] + t_cp
        edges.append({"parent": parent, "child": child, "shared_frames": len(shared[best]),
                      "transfer_median_px": score})
    # 3. board poses in the world, for frames seen by >= 2 cameras
    frames = sorted(f for f in set().union(*(poses[n].keys() for n in names))
                    if sum(f in poses[n] for n in names) >= 2)
    if max_frames is not None and len(frames) > max_frames:
        frames = [frames[i] for i in np.linspace(0, len(frames) - 1, max_frames).round().astype(int)]
    if not frames:
        raise CalibrationError("no frame shows the board to two cameras at once")
    board_R, board_t = [], []
    for f in frames:
        view = min((n for n in names if f in poses[n]), key=lambda n: poses[n][f].rms / np.sqrt(poses[n][f].n))
        p = poses[view][f]
        board_R.append(R_world[view].T @ p.R)
        board_t.append(R_world[view].T @ (p.t - t_world[view]))
    # observations
    cam_of, frame_of, obj, pix = [], [], [], []
    frame_index = {f: k for k, f in enumerate(frames)}
    for ci, name in enumerate(names):
        for f in frames:
            if f in poses[name]:
                ids, xy = data[name][f]
                cam_of += [ci] * len(ids)
                frame_of += [frame_index[f]] * len(ids)
                obj.append(board.object_points(ids))
                pix.append(xy)
    cam_of, frame_of = np.array(cam_of), np.array(frame_of)
    obj, pix = np.concatenate(obj), np.concatenate(pix)
    Ks = np.stack([rig[n].matrix for n in names])
    dists = np.stack([rig[n].distortions for n in names])
    ref = names.index(reference)
    free = [ci for ci in range(len(names)) if ci != ref]
    slot = {ci: k for k, ci in enumerate(free)}
    n_cam_params = 6 * len(free)

    def unpack(x):
        cam_r = np.zeros((len(names), 3))
        cam_t = np.zeros((len(names), 3))
        for ci in free:
            cam_r[ci] = x[6 * slot[ci]: 6 * slot[ci] + 3]
            cam_t[ci] = x[6 * slot[ci] + 3: 6 * slot[ci] + 6]
        fr = x[n_cam_params:].reshape(-1, 6)
        return rodrigues(cam_r), cam_t, rodrigues(fr[:, :3]), fr[:, 3:]

    x0 = np.zeros(n_cam_params + 6 * len(frames))
    for ci in free:
        x0[6 * slot[ci]: 6 * slot[ci] + 3] = rotation_vector(R_world[names[ci]])
        x0[6 * slot[ci] + 3: 6 * slot[ci] + 6] = t_world[names[ci]]
    for k in range(len(frames)):
        x0[n_cam_params + 6 * k: n_cam_params + 6 * k + 3] = rotation_vector(board_R[k])
        x0[n_cam_params + 6 * k + 3: n_cam_params + 6 * k + 6] = board_t[k]

    def residuals(x, keep):
        cR, ct, fR, ft = unpack(x)
        c, f = cam_of[keep], frame_of[keep]
        Xw = np.einsum("nij,nj->ni", fR[f], obj[keep]) + ft[f]
        Xc = np.einsum("nij,nj->ni", cR[c], Xw) + ct[c]
        K = Ks[c]
        proj = _project_obs(Xc, K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 0, 1], dists[c])
        return (proj - pix[keep]).ravel()

    def sparsity(keep):
        idx = np.flatnonzero(keep)
        rows, cols = [], []
        for axis in (0, 1):
            r = 2 * np.arange(idx.size) + axis
            for j in range(6):
                rows.append(r)
                cols.append(n_cam_params + 6 * frame_of[idx] + j)
                has = cam_of[idx] != ref
                rows.append(r[has])
                cols.append(np.array([6 * slot[c] + j for c in cam_of[idx][has]], dtype=np.int64))
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        return coo_matrix((np.ones(rows.size, dtype=np.int8), (rows, cols)), shape=(2 * idx.size, x0.size)).tocsr()

    keep = np.ones(len(cam_of), dtype=bool)
    initial = np.linalg.norm(residuals(x0, keep).reshape(-1, 2), axis=1)
    result = least_squares(residuals, x0, jac_sparsity=sparsity(keep), args=(keep,), loss=loss, f_scale=f_scale,
                           x_scale="jac", method="trf", max_nfev=200)
    first = np.linalg.norm(result.fun.reshape(-1, 2), axis=1)
    threshold = outlier_px if outlier_px is not None else max(4.0, 6.0 * float(np.median(first)))
    keep[np.flatnonzero(keep)[first > threshold]] = False
    n_outliers = int((~keep).sum())
    if n_outliers:
        result = least_squares(residuals, result.x, jac_sparsity=sparsity(keep), args=(keep,), loss=loss,
                               f_scale=f_scale, x_scale="jac", method="trf", max_nfev=200)
    final = np.linalg.norm(result.fun.reshape(-1, 2), axis=1)
    cR, ct, fR, ft = unpack(result.x)
    cameras = [rig[n].copy(rotation=cR[ci], translation=ct[ci]) for ci, n in enumerate(names)]
    per_camera = {}
    for ci, n in enumerate(names):
        e = final[cam_of[keep] == ci]
        per_camera[n] = {"views": len(poses[n]), "corners": int(e.size),
                         "median_px": float(np.median(e)) if e.size else None,
                         "rms_px": float(np.sqrt(np.mean(e ** 2))) if e.size else None}
    report = {"reference": reference, "frames": len(frames), "observations": int(keep.sum()),
              "outliers_dropped": n_outliers, "outlier_threshold_px": threshold,
              "initial_median_px": float(np.median(initial)), "median_px": float(np.median(final)),
              "rms_px": float(np.sqrt(np.mean(final ** 2))), "cameras": per_camera, "tree": edges,
              "shared_frames": {f"{a}-{b}": v for (a, b), v in links.items()}, "converged": bool(result.success)}
    log.info("bundle adjustment: median %.3f px -> %.3f px over %d corners, %d frames",
             report["initial_median_px"], report["median_px"], report["observations"], len(frames))
    return ExtrinsicCalibration(rig=CameraRig(cameras, rig.metadata),
                                board_poses={f: (fR[k], ft[k]) for k, f in enumerate(frames)},
                                report=report, residuals=final,
                                views_per_frame={f: sum(f in poses[n] for n in names) for f in frames})


def compare_rigs(estimated: CameraRig, reference: CameraRig, *, scale: bool = True) -> dict:
    """Align ``reference``'s world to ``estimated``'s (rotation from the cameras' orientations, then
    scale and offset from their centres) and report, per camera, the rotation angle (degrees)
    between the two orientations and the distance (in ``estimated``'s units) between the centres."""
    names = [n for n in estimated.names if n in reference.names]
    if len(names) < 2:
        raise ValueError("compare_rigs needs at least two cameras present in both rigs")
    # X_est = s Q X_ref + c, so R_est Q = R_ref for every camera
    M = sum(estimated[n].rotation.T @ reference[n].rotation for n in names)
    U, _, Vt = np.linalg.svd(M)
    Q = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    A = np.stack([estimated[n].center for n in names])
    B = np.stack([Q @ reference[n].center for n in names])
    a0, b0 = A.mean(axis=0), B.mean(axis=0)
    s = float(np.sum((A - a0) * (B - b0)) / np.sum((B - b0) ** 2)) if scale else 1.0
    c = a0 - s * b0
    out = {"scale": s, "cameras": {}}
    for n, a, b in zip(names, A, B):
        out["cameras"][n] = {"rotation_deg": rotation_angle_deg(estimated[n].rotation @ Q, reference[n].rotation),
                             "center_m": float(np.linalg.norm(a - (s * b + c)))}
    rot = [v["rotation_deg"] for v in out["cameras"].values()]
    cen = [v["center_m"] for v in out["cameras"].values()]
    out.update(max_rotation_deg=max(rot), max_center_m=max(cen))
    return out
