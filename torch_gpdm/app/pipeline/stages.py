"""``torch-gpdm pipeline``: a capture session or marker CSV to a flight model, cached per stage.

Stages, each writing into the output folder ``DIR`` (see :mod:`.cache` for caching):

1. ``markers``: 3-D markers ``markers.csv`` (AEML layout, at the recording's full rate) from a
   marker CSV (a frame range), a capture session (detection and triangulation, in centimetres; its
   unnamed tracks, kept in ``tracks.csv``, named with a GPDM prior when ``prior`` is given:
   :mod:`.labels`) or ``synthetic``;
2. ``joints``: joint angles of the bat skeleton fitted to the markers at the full rate (so that
   every frame starts from its neighbour's solution and stays on its branch: continuous angles),
   then every n-th frame written to ``joints.csv`` (radians / cm); ``joints_report.json``
   (residuals, and how well the markers determine each joint) and the calibrated ``skeleton.json``;
3. ``gpdm``: a GPDM ``model.pt`` on the joints the paper models (``joints="paper"``: the body's
   rotation about its one-wingbeat running mean and the wing joints the markers determine; not the
   torso displacement ``body_x, body_y, body_z``, not poorly determined joints, not a channel
   that mostly drifts: :mod:`.course`) and its latents ``latents.csv``; the report
   measures the manifold (:mod:`.cycles`): channel steps and ranges, how closely the latent
   trajectory returns after a wingbeat, and how much of the simulated cycle survives;
4. ``phases``: body speed from the base pose, split into accelerating / coasting phases
   (:mod:`.phases`), ``phases.csv``, and how the phases separate on the manifold;
5. ``figures``: ``fig4_flight_phases.png`` (the paper's Fig. 4), the latent space, the joint
   angles with their reconstruction and the loss.

``report.json`` says per stage whether it ran or was cached, its seconds and its key numbers.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from torch_gpdm.files import write_csv, write_json

from .cache import StageCache, file_digest, stage_key
from .course import MAX_DRIFT, drift_fractions, split_course
from .cycles import manifold_report
from .phases import PHASE_NAMES, body_speed, dominant_period, find_phases, phase_separation, wingbeat_period
from .sources import detect_and_triangulate, source_kind, synthetic_markers

log = logging.getLogger("torch_gpdm.pipeline")

__all__ = ["JOINT_SELECTIONS", "KEEP_ROUNDS", "STAGES", "TORSO_DISPLACEMENT", "PipelineOptions", "round_check",
           "run_pipeline"]

STAGES = ("markers", "joints", "gpdm", "phases", "figures")
#: the largest fraction of a channel's frames whose undetermined values may be bridged in time
MAX_BRIDGED = 0.25
#: ``paper``: the body's rotation and the determined wing joints; ``observed``: every joint some
#: marker moves, except the torso displacement
JOINT_SELECTIONS = ("paper", "observed")
#: ``PipelineOptions.keep_round``: which round's GPDM the pipeline keeps (see :func:`round_check`)
KEEP_ROUNDS = ("rollout", "last")
#: joint coordinates left out of the GPDM: where the body is, not how it moves
TORSO_DISPLACEMENT = ("body_x", "body_y", "body_z")
#: skeleton points that carry the base pose; the speed needs at least three of them
TORSO_POINTS = ("sternum", "lumbar", "shoulder_R", "shoulder_L")


#: every file a run writes into its folder (``tracks.csv`` only for a session with a prior)
RUN_FILES = ("markers.csv", "tracks.csv", "joints.csv", "joints_full.csv", "joints_report.json", "skeleton.json",
             "model.pt", "latents.csv", "phases.csv", "report.json", "fig2_latent_space.png", "fig3_joint_angles.png",
             "fig4_flight_phases.png", "loss.png")


@dataclass
class PipelineOptions:
    """Options of every stage (a stage's cache key holds only the options it uses)."""

    frames: tuple[int | None, int | None] | None = None  # marker rows START:STOP
    every: int = 1  # model every n-th frame (the joints are fitted at the full rate)
    frame_rate: float | None = None  # Hz of the markers before ``every``; default: the source's
    length_unit: str | None = None  # of the markers; default: the file's (C3D states it), else cm
    synthetic_frames: int = 240
    seed: int = 0
    skeleton: str = "bat"
    mapping: dict[str, str] | None = None  # marker -> skeleton point (for named tracks)
    prior: str | None = None  # GPDM checkpoint that names a session's unnamed tracks
    session_scale: float = 100.0  # session (calibration) units -> skeleton units: metres -> cm
    calibration: str = "constants"
    smoothness: float = 0.0
    joints: str = "paper"  # the GPDM's channels: "paper" or "observed" (see JOINT_SELECTIONS)
    latent_dim: int = 3
    order: int = 2
    kernel: str = "rbf"  # bounded rollouts by construction; chosen on Cynopterus 01-06 (README)
    balance: float | str = 10.0  # B-GPDM weight of the dynamics: the cyclic manifold, by measurement (README)
    rounds: int = 100
    iterations: int = 10
    # which round's model the GPDM stage keeps: "rollout", of checks every check_every rounds the one
    # whose mean prediction best follows each run's last two wingbeats (steadier over fit paths on
    # Cynopterus 01-06, README); "last", the last round's
    keep_round: str = "rollout"
    check_every: int = 10
    phase_smoothing: float | None = None  # frames; default half a wingbeat (the speed's period)
    phase_min_length: int | None = None  # frames; default one wingbeat
    quick: bool = False
    progress: bool = False

    def effective(self) -> PipelineOptions:
        """The options after ``quick`` (a small, fast fit for tests and CI)."""
        if not self.quick:
            return self
        out = PipelineOptions(**asdict(self))
        out.rounds, out.iterations = min(self.rounds, 8), min(self.iterations, 5)
        out.synthetic_frames = min(self.synthetic_frames, 160)
        return out


def _read_joints_csv(path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """``(joint names, frames (T,), values (T, J))`` of a ``joints.csv`` (empty cells as NaN)."""
    with open(path) as stream:
        header = stream.readline().strip().split(",")
    table = np.genfromtxt(path, delimiter=",", skip_header=1, dtype=np.float64, ndmin=2)
    return header[1:], table[:, 0].astype(np.int64), table[:, 1:]


class _Run:
    """One pipeline run: the cache, the report and the chaining of stage keys."""

    def __init__(self, out: Path, options: PipelineOptions):
        self.out, self.options = out, options
        self.cache = StageCache(out)
        self.upstream: str | None = None
        self.dirty = False
        self.stages: dict[str, dict] = {}

    def stage(self, name: str, options: dict, inputs: dict[str, Path], work) -> dict:
        """Run ``work() -> (outputs, summary)`` unless its manifest is current; the summary."""
        digests = {label: file_digest(path, exclude=self.out) for label, path in inputs.items()}
        key = stage_key(name, options, digests, self.upstream)
        started = time.perf_counter()
        # once a stage has run, the ones after it run too: their inputs were just rewritten
        manifest = None if self.dirty else self.cache.lookup(name, key)
        if manifest is not None:
            status = "cached"
            log.info("%s: cached (%s)", name, ", ".join(manifest["outputs"]))
        else:
            status, self.dirty = "ran", True
            self.cache.forget(name)
            log.info("%s: running", name)
            outputs, summary = work()
            manifest = self.cache.record(name, key, outputs, summary, time.perf_counter() - started)
        self.upstream = key
        self.stages[name] = {"status": status, "seconds": time.perf_counter() - started,
                             "seconds_when_run": manifest["seconds"], "outputs": sorted(manifest["outputs"]),
                             **manifest["summary"]}
        return manifest["summary"]


def _markers_stage(run: _Run, source, kind: str) -> dict:
    opts = run.options
    target = run.out / "markers.csv"
    if kind == "synthetic":
        options = {"frames": opts.synthetic_frames, "seed": opts.seed}
        inputs = {}
    else:
        options = {"frames": opts.frames}
        inputs = {"source": Path(source)}
        if kind == "session":
            options.update(session_scale=opts.session_scale, prior=opts.prior,
                           skeleton=opts.skeleton if opts.prior else None)
            if opts.prior:
                inputs["prior"] = Path(opts.prior)

    def work():
        from capture.files import MarkerTrajectories, read_markers, write_markers_csv

        summary: dict = {"source": str(source), "kind": kind}
        if kind == "synthetic":
            trajectory, truth = synthetic_markers(opts.synthetic_frames, seed=opts.seed)
            summary["frame_rate"] = truth["frame_rate"]
            summary["truth"] = {"transition_frame": truth["transition_frame"]}
        elif kind == "session":
            result, report = detect_and_triangulate(source, progress=opts.progress)
            names, points = result.names, result.points * opts.session_scale
            summary["frame_rate"] = report.get("frame_rate")
            summary["capture"] = {k: report[k] for k in ("detections", "route") if k in report}
            if opts.prior:
                from kinematics import resolve_skeleton

                from .labels import label_tracks_with_prior

                write_markers_csv(run.out / "tracks.csv", names, points)
                tree = resolve_skeleton(opts.skeleton)
                names, points, summary["labels"] = label_tracks_with_prior(points, opts.prior, tree,
                                                                           progress=opts.progress)
            trajectory = MarkerTrajectories(names, points, source=str(source))
        else:
            trajectory = read_markers(source)  # CSV, NPZ or C3D (which states its rate and unit)
            summary["frame_rate"] = trajectory.frame_rate
            if trajectory.unit:
                if opts.length_unit and opts.length_unit != trajectory.unit:
                    raise ValueError(f"{source} is in {trajectory.unit}, but --length-unit says {opts.length_unit}; "
                                     "leave --length-unit out for a file that states its unit")
                summary["length_unit"] = trajectory.unit
        if kind != "synthetic" and opts.frames is not None:
            trajectory = trajectory.rows(*opts.frames)
        names, positions = trajectory.names, trajectory.points
        if positions[:: opts.every].shape[0] < 3:
            raise ValueError(f"{source}: {positions[:: opts.every].shape[0]} marker frames after --frames/--every; "
                             "the pipeline needs at least 3")
        write_markers_csv(target, names, positions)
        summary.update(frames=int(positions.shape[0]), markers=list(names),
                       visible_fraction=float(np.isfinite(positions).all(-1).mean()))
        return ["markers.csv"] + (["tracks.csv"] if "labels" in summary else []), summary

    return run.stage("markers", options, inputs, work)


def _torso_check(tree, names, mapping) -> None:
    from kinematics.markers import resolve_markers

    _, points = resolve_markers(tree, names, mapping=mapping)
    torso = [p for p in points if p in TORSO_POINTS]
    if len(torso) < 3:
        raise ValueError(f"the markers map to {len(torso)} torso point(s) ({', '.join(torso) or 'none'}); the "
                         f"body's pose and speed need at least 3 of {', '.join(TORSO_POINTS)} (AEML names str, "
                         "lmb, shdR, shdL; a capture session's unnamed tracks need a marker map, or a prior "
                         "(--prior MODEL.pt) that names them)")


def _write_joints(path, fit, every: int):
    """``joints.csv``: every ``every``-th fitted row, numbered ``0, 1, ...`` at the model's rate
    (``joints_full.csv``: every row)."""
    angles = fit.angles[::every].detach().cpu().numpy().astype(np.float64)
    rows = ([k] + ["" if not np.isfinite(v) else repr(float(v)) for v in row] for k, row in enumerate(angles))
    return write_csv(path, ["frame"] + list(fit.joint_names), rows)


def _joints_stage(run: _Run) -> dict:
    opts = run.options
    options = {"skeleton": opts.skeleton, "mapping": opts.mapping, "calibration": opts.calibration,
               "smoothness": opts.smoothness, "every": opts.every}

    def work():
        from capture.files import read_markers_csv
        from kinematics import bat_joint_groups, resolve_skeleton, save_skeleton
        from kinematics.trial import fit_trial

        tree = resolve_skeleton(opts.skeleton)
        trajectory = read_markers_csv(run.out / "markers.csv")
        _torso_check(tree, trajectory.names, opts.mapping)
        result = fit_trial(tree, trajectory, mapping=opts.mapping, calibration=opts.calibration,
                           smoothness=opts.smoothness, progress=opts.progress)
        report = result.report()
        report["every"] = opts.every
        _write_joints(run.out / "joints.csv", result.fit, opts.every)
        _write_joints(run.out / "joints_full.csv", result.fit, 1)
        write_json(run.out / "joints_report.json", report)
        save_skeleton(result.tree, run.out / "skeleton.json")
        summary = {k: report[k] for k in ("median_residual", "p95_residual", "unobserved_joints",
                                          "poorly_determined_joints")}
        kept = result.fit.fitted[:: opts.every]
        summary.update(frames=int(kept.numel()), frames_fitted=int(kept.sum()), frames_full_rate=report["frames"],
                       joints=len(result.fit.joint_names), determined_joints=result.fit.determined_joints,
                       groups=bat_joint_groups(result.tree))
        return ["joints.csv", "joints_full.csv", "joints_report.json", "skeleton.json"], summary

    return run.stage("joints", options, {}, work)


def _gpdm_channels(names: list[str], values: np.ndarray, joints_summary: dict, selection: str) -> list[int]:
    """Columns of ``joints.csv`` the GPDM models (see :data:`JOINT_SELECTIONS`)."""
    unobserved = set(joints_summary.get("unobserved_joints", []))
    allowed = None
    if selection == "paper":
        groups = joints_summary.get("groups") or {}
        determined = set(joints_summary.get("determined_joints", names))
        paper = [n for group, members in groups.items() if group == "body_rotation" or group.startswith("wing")
                 for n in members]
        # a skeleton without the bat's groups: every determined joint
        allowed = (set(paper) if paper else set(names)) & determined
    fitted = np.isfinite(values).all(1)
    keep = []
    for j, name in enumerate(names):
        if name in TORSO_DISPLACEMENT or name in unobserved or (allowed is not None and name not in allowed):
            continue
        if np.ptp(values[fitted, j]) <= 1e-9 * (1.0 + np.abs(values[fitted, j]).max()):
            continue  # a joint that never moves carries nothing for the latent space
        keep.append(j)
    return keep


def _bridge_undetermined(run: _Run, values: np.ndarray, keep: list[int]) -> tuple[np.ndarray, dict]:
    """``joints.csv``'s columns ``keep``, with every value its frame's markers do not determine
    (Gauss-Newton standard error above ``kinematics.determination.MAX_ERROR``: an occluded digit,
    one marker for two joints) interpolated in time from the frames that determine it; and how
    many values each channel had bridged. Ends are held at the nearest determined value."""
    from capture.files import read_markers_csv
    from kinematics import load_skeleton, resolve_markers
    from kinematics.determination import MAX_ERROR, frame_standard_errors, residual_variance

    tree = load_skeleton(run.out / "skeleton.json")
    markers = read_markers_csv(run.out / "markers.csv")
    used, points = resolve_markers(tree, markers.names, mapping=run.options.mapping)
    every = run.options.every
    target = torch.as_tensor(markers.select(used).points[::every], dtype=tree.theta.dtype)
    q = torch.as_tensor(values, dtype=tree.theta.dtype)
    ok = torch.isfinite(q).all(-1)
    pidx = torch.tensor([tree.point_index(p) for p in points], dtype=torch.long)
    visible = torch.isfinite(target[ok]).all(-1)
    x = tree.point_positions(q[ok], pidx)
    residuals = torch.where(visible, torch.linalg.vector_norm(x - target[ok], dim=-1),
                            torch.full_like(x[..., 0], float("nan")))
    errors = np.full(values.shape, np.inf)
    errors[ok.numpy()] = frame_standard_errors(tree, q[ok], visible, pidx, residual_variance(residuals)).numpy()
    data = values[:, keep].copy()
    bridged = {}
    fitted = np.flatnonzero(ok.numpy())
    for c, j in enumerate(keep):
        good = fitted[errors[fitted, j] <= MAX_ERROR]
        if 0 < len(good) < len(fitted):
            data[fitted, c] = np.interp(fitted, good, values[good, j])
        bridged[tree.joint_names[j]] = int(len(fitted) - len(good)) if len(good) else 0
    return data, bridged


def _beat_channels(runs: list[torch.Tensor], channels: list[str], joints_summary: dict,
                   window: int) -> tuple[list[torch.Tensor], list[str], dict]:
    """The paper's channels as wingbeat channels (:mod:`.course`): the body's rotation about its
    one-wingbeat running mean, and no channel whose running mean carries more than
    ``MAX_DRIFT`` of its variance. Returns the runs, the channels and what was done."""
    body = set((joints_summary.get("groups") or {}).get("body_rotation", []))
    relative = [c for c, name in enumerate(channels) if name in body]
    beats = [split_course(r.numpy(), relative, window)[0] for r in runs]
    fractions = drift_fractions(beats, window)
    drifting = [c for c in range(len(channels)) if fractions[c] > MAX_DRIFT]
    keep = [c for c in range(len(channels)) if c not in drifting]
    if drifting:
        log.info("gpdm: left out %s: their one-wingbeat running mean carries over %.0f %% of their variance "
                 "(a drift or level shift, not a wingbeat)", ", ".join(channels[c] for c in drifting), 100 * MAX_DRIFT)
    done = {"beat_relative": [channels[c] for c in relative], "window": window,
            "drifting": {channels[c]: round(float(fractions[c]), 3) for c in drifting}}
    return [torch.as_tensor(b[:, keep]) for b in beats], [channels[c] for c in keep], done


def _gpdm_stage(run: _Run, joints_summary: dict) -> dict:
    opts = run.options
    options = {k: getattr(opts, k) for k in ("joints", "latent_dim", "order", "kernel", "balance", "rounds",
                                             "iterations", "keep_round", "check_every")}

    def work():
        from torch_gpdm.model import GPDM
        from torch_gpdm.training import fit

        names, frames, values = _read_joints_csv(run.out / "joints.csv")
        keep = _gpdm_channels(names, values, joints_summary, opts.joints)
        data, bridged = _bridge_undetermined(run, values, keep)
        # a joint its frames' markers leave undetermined in over a quarter of the frames is no channel
        frequent = [c for c, j in enumerate(keep) if bridged[names[j]] > MAX_BRIDGED * len(data)]
        keep = [j for c, j in enumerate(keep) if c not in frequent]
        data = np.delete(data, frequent, axis=1)
        channels = [names[j] for j in keep]
        fitted = np.isfinite(data).all(1)
        runs, rows, start = [], [], None
        for t, good in enumerate(np.append(fitted, False)):
            if good and start is None:
                start = t
            elif not good and start is not None:
                if t - start > opts.order + 1:  # a run must hold at least one dynamics pair
                    runs.append(torch.as_tensor(data[start:t]))
                    rows.extend(range(start, t))
                start = None
        flapping, wingbeat = _wingbeat(run)
        course = {}
        if opts.joints == "paper" and runs and wingbeat and round(wingbeat) >= 2:
            runs, channels, course = _beat_channels(runs, channels, joints_summary, round(wingbeat))
        if not runs or len(channels) <= opts.latent_dim:
            raise ValueError(f"joints.csv: {len(rows)} usable frames and {len(channels)} moving joints; the GPDM "
                             f"needs runs longer than {opts.order + 1} frames and more joints than --latent-dim "
                             f"{opts.latent_dim}")
        model = GPDM(runs, latent_dim=opts.latent_dim, order=opts.order, kernel=opts.kernel, channels=channels)
        model, history = fit(model, balance=opts.balance, rounds=opts.rounds, iterations=opts.iterations,
                             progress=opts.progress, early_stopping=round_check(runs, wingbeat, opts))
        report = history.as_dict()
        report.update(frames=model.n_frames, sequences=len(runs), dims=model.data_dim, latent_dim=model.latent_dim)
        manifold = manifold_report(model, [r.numpy() for r in runs], wingbeat)
        model.save(run.out / "model.pt", metadata={"source": "pipeline", "channels": channels,
                                                   "frames": frames[rows].tolist(), "fit": report,
                                                   "objective": list(history.objective),
                                                   "beat_relative": course.get("beat_relative", []),
                                                   "course_window": course.get("window")})
        latents = model.X.detach().cpu().numpy()
        write_csv(run.out / "latents.csv", ["frame"] + [f"x{i + 1}" for i in range(latents.shape[1])],
                  ([int(frames[r])] + [repr(float(v)) for v in x] for r, x in zip(rows, latents)))
        summary = {"channels": channels, "frames": int(model.n_frames), "sequences": len(runs),
                   "bridged_values": bridged,
                   "final_objective": float(history.final_objective), "rounds": int(history.rounds),
                   "kept_round": history.best_round or int(history.rounds),
                   "wingbeat_frames": wingbeat, "wingbeat_marker": flapping,
                   "beat_relative_channels": course.get("beat_relative", []),
                   "drifting_channels": course.get("drifting", {}), "manifold": manifold}
        return ["model.pt", "latents.csv"], summary

    return run.stage("gpdm", options, {}, work)


#: ``keep_round="rollout"``: the mean prediction runs this many times the wingbeats it is compared with
ROLLOUT_HORIZON = 3.0


def round_check(runs: list[torch.Tensor], wingbeat: float | None, opts: PipelineOptions):
    """``keep_round="rollout"``: an :class:`~torch_gpdm.validation.EarlyStopping` that never stops the
    fit but keeps, of its checks, the round whose mean prediction, rolled on from the end of each run
    for 6 wingbeats, best follows that run's last two (:class:`~torch_gpdm.validation.RolloutError`;
    these frames are fitted, so this chooses a round, it does not validate one). Without a wingbeat,
    each run's last quarter. ``"last"``: ``None``."""
    from torch_gpdm.validation import EarlyStopping, RolloutError

    if opts.keep_round == "last":
        return None
    ends = [run[-min(len(run), max(2, round(2 * wingbeat) if wingbeat else len(run) // 4)):] for run in runs]
    check = RolloutError(ends, list(range(len(runs))), horizon=ROLLOUT_HORIZON)
    return EarlyStopping(check, every=min(opts.check_every, opts.rounds), patience=opts.rounds)


def _wingbeat(run: _Run) -> tuple[str | None, float | None]:
    """The flapping marker and the wingbeat (frames at the model's rate), from the full-rate markers."""
    from capture.files import read_markers_csv

    markers = read_markers_csv(run.out / "markers.csv")
    flapping, period = wingbeat_period(markers.points)
    return markers.names[flapping], (None if period is None else period / run.options.every)


def _frame_rate(run: _Run, markers_summary: dict) -> float | None:
    rate = run.options.frame_rate or markers_summary.get("frame_rate")
    return None if rate is None else float(rate) / run.options.every


def _phases_stage(run: _Run, markers_summary: dict, gpdm_summary: dict) -> dict:
    opts = run.options
    frame_rate = _frame_rate(run, markers_summary)
    unit = markers_summary.get("length_unit") or opts.length_unit or "cm"
    options = {"smoothing": opts.phase_smoothing, "min_length": opts.phase_min_length, "frame_rate": frame_rate,
               "length_unit": unit}

    def work():
        _, frames, _ = _read_joints_csv(run.out / "joints.csv")
        names, _, full = _read_joints_csv(run.out / "joints_full.csv")
        base = full[:, [names.index(n) for n in TORSO_DISPLACEMENT]]
        fitted = np.isfinite(base).all(1)
        model_rows = np.arange(0, len(base), opts.every)
        kept = np.flatnonzero(fitted[model_rows])
        if len(kept) < 3:
            raise ValueError("joints.csv: fewer than 3 fitted frames; no body speed")
        known = np.flatnonzero(fitted)
        # gaps are bridged linearly (the speed is a property of the flight, not of the fit); the
        # speed is measured at the full rate over one model step each side, then taken every n-th
        # frame, so no speed rests on one difference of two noisy frames (the edges included)
        filled = np.stack([np.interp(np.arange(len(base)), known, base[known, k]) for k in range(3)], 1)
        full_rate = None if frame_rate is None else frame_rate * opts.every
        speed = body_speed(filled, full_rate, window=opts.every if opts.every > 1 else 0)[model_rows]
        if full_rate is None:
            speed = speed * opts.every  # per model frame
        rows = np.arange(kept[0], kept[-1] + 1)
        speed = speed[rows]
        n = len(speed)
        # the wingbeat the gpdm stage found from the full-rate markers
        flapping, wingbeat = gpdm_summary.get("wingbeat_marker"), gpdm_summary.get("wingbeat_frames")
        wingbeat = wingbeat or dominant_period(speed)  # no flapping marker: the speed's own surge
        smoothing = opts.phase_smoothing if opts.phase_smoothing is not None else \
            (wingbeat / 2 if wingbeat else max(2.0, n / 30))
        min_length = opts.phase_min_length if opts.phase_min_length is not None else \
            (max(3, round(wingbeat)) if wingbeat else max(3, n // 10))
        phases = find_phases(speed, smoothing=smoothing, min_length=min_length)
        phase_frames = frames[rows[0]: rows[-1] + 1]
        write_csv(run.out / "phases.csv", ["frame", "speed", "smoothed_speed", "acceleration", "phase"],
                  ([int(f), repr(float(s)), repr(float(m)), repr(float(a)), PHASE_NAMES[k]]
                   for f, s, m, a, k in zip(phase_frames, speed, phases.smoothed_speed, phases.acceleration,
                                            phases.labels)))
        latents = np.genfromtxt(run.out / "latents.csv", delimiter=",", skip_header=1, ndmin=2)
        label_of = dict(zip(phase_frames.tolist(), phases.labels.tolist()))
        on_manifold = np.array([f in label_of for f in latents[:, 0].astype(int)])
        latent_labels = np.array([label_of[f] for f in latents[on_manifold, 0].astype(int)])
        separation = phase_separation(latents[on_manifold, 1:], latent_labels)
        summary = {"speed_unit": f"{unit}/s" if frame_rate else f"{unit}/frame", "frame_rate": frame_rate,
                   "wingbeat_frames": wingbeat, "wingbeat_marker": flapping,
                   "smoothing_frames": float(smoothing), "min_length_frames": int(min_length),
                   "speed": {"min": float(speed.min()), "median": float(np.median(speed)), "max": float(speed.max())},
                   **phases.as_dict(frame_rate), "manifold": separation}
        return ["phases.csv"], summary

    return run.stage("phases", options, {}, work)


def _figures_stage(run: _Run, gpdm_summary: dict) -> dict:
    def work():
        from torch_gpdm.errors import GPDMNumericalError
        from torch_gpdm.model import GPDM
        from torch_gpdm.plotting import plot_joint_angles, plot_latent_space, plot_loss

        from .figures import paper_channels, plot_flight_phases

        model = GPDM.load(run.out / "model.pt")
        table = np.genfromtxt(run.out / "phases.csv", delimiter=",", skip_header=1, dtype=str, ndmin=2)
        frames = table[:, 0].astype(int)
        speed, smoothed = table[:, 1].astype(float), table[:, 2].astype(float)
        labels = np.array([PHASE_NAMES.index(p) for p in table[:, 4]])
        latents = np.genfromtxt(run.out / "latents.csv", delimiter=",", skip_header=1, ndmin=2)
        summary_path = run.cache.manifests / "phases.json"
        phases = json.loads(summary_path.read_text())["summary"]
        label_of = dict(zip(frames.tolist(), labels.tolist()))
        latent_labels = np.array([label_of.get(int(f), -1) for f in latents[:, 0]])
        unit = phases["speed_unit"]
        time_axis = frames / phases["frame_rate"] if phases["frame_rate"] else frames
        plot_flight_phases(time_axis, speed, smoothed, labels, latents[:, 1:], latent_labels,
                           time_label="time (s)" if phases["frame_rate"] else "frame", speed_label=f"speed ({unit})",
                           path=run.out / "fig4_flight_phases.png")
        # the extrapolation: two wingbeats of mean prediction past the data (a rollout that
        # diverges is left out of the figures and named in the report)
        wingbeat = gpdm_summary.get("wingbeat_frames")
        steps = max(2, round(2 * wingbeat) if wingbeat else model.n_frames // 2)
        try:
            future, note = model.mean_trajectory(steps), None
        except GPDMNumericalError as error:
            future, note = None, str(error)
            log.warning("figures: no extrapolation: %s", error)
        plot_latent_space(model, simulated=future, path=run.out / "fig2_latent_space.png", title="latent space")
        plot_joint_angles(model, extrapolated=future, channels=paper_channels(model.channels),
                          path=run.out / "fig3_joint_angles.png")
        plot_loss(model.metadata.get("objective", []), path=run.out / "loss.png")
        outputs = ["fig4_flight_phases.png", "fig2_latent_space.png", "fig3_joint_angles.png", "loss.png"]
        return outputs, {"figures": outputs, "extrapolated_steps": steps if future is not None else 0,
                         "extrapolation_diverged": note}

    return run.stage("figures", {}, {}, work)


def run_pipeline(source, out, options: PipelineOptions | None = None) -> dict:
    """Run (or resume) the pipeline on ``source`` into the folder ``out``; the report (also
    written to ``out/report.json``).

    Args:
        source: a marker CSV, a capture session folder / manifest, or ``"synthetic"``.
        out: output folder (created); finished stages found there are reused.
        options: :class:`PipelineOptions` (default options when omitted).
    Raises:
        FileNotFoundError: ``source`` does not exist.
        ValueError: bad options, or data a stage cannot use (named in the message).
    """
    options = (options or PipelineOptions()).effective()
    if options.every < 1:
        raise ValueError(f"every must be >= 1, got {options.every}")
    if options.latent_dim < 1:
        raise ValueError(f"latent_dim must be >= 1, got {options.latent_dim}")
    if options.joints not in JOINT_SELECTIONS:
        raise ValueError(f"joints must be one of {JOINT_SELECTIONS}, got {options.joints!r}")
    if options.keep_round not in KEEP_ROUNDS or options.check_every < 1:
        raise ValueError(f"keep_round must be one of {KEEP_ROUNDS} and check_every >= 1, got {options.keep_round!r} "
                         f"and {options.check_every!r}")
    if not (np.isfinite(options.session_scale) and options.session_scale > 0):
        raise ValueError(f"session_scale must be a positive number, got {options.session_scale!r}")
    kind = source_kind(source)
    if options.prior is not None:
        if kind != "session":
            raise ValueError(f"a prior names a capture session's unnamed tracks; {source} is "
                             f"{'the synthetic flight' if kind == 'synthetic' else 'a marker CSV'}, whose markers "
                             "have names already")
        if options.mapping is not None:
            raise ValueError("give a marker map or a prior for the session's tracks, not both")
        if not Path(options.prior).is_file():
            raise FileNotFoundError(f"no GPDM checkpoint at {options.prior} (the prior that names the tracks)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run = _Run(out, options)
    started = time.perf_counter()
    steps = [lambda: _markers_stage(run, source, kind), lambda: _joints_stage(run),
             lambda: _gpdm_stage(run, run.stages["joints"]),
             lambda: _phases_stage(run, run.stages["markers"], run.stages["gpdm"]),
             lambda: _figures_stage(run, run.stages["gpdm"])]
    bar = None
    if options.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(STAGES), desc="pipeline", unit="stage")
    failed = None
    try:
        for name, step in zip(STAGES, steps):
            if bar is not None:
                bar.set_postfix_str(name)
            try:
                step()
            except Exception as error:
                failed = {"stage": name, "error": f"{type(error).__name__}: {error}"}
                run.stages[name] = {"status": "failed", "error": failed["error"]}
                raise
            if bar is not None:
                bar.update()
    finally:
        if bar is not None:
            bar.close()
        # the report of this run, also when a stage failed (an interrupt leaves the last one)
        report = {"source": str(source), "kind": kind, "out": str(out), "seconds": time.perf_counter() - started,
                  "options": {k: v for k, v in asdict(options).items() if k != "progress"},
                  "stages": run.stages, "failed": failed}
        if failed is not None:
            write_json(out / "report.json", report)
    write_json(out / "report.json", report)
    return report
