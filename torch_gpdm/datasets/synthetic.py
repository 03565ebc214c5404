"""A built-in synthetic bat flight: one wing's joint angles (degrees) over an accelerating then
coasting flight, from a small kinematic model. No files needed, deterministic for a seed.

Model, per frame ``t`` (seconds):

* effort ``w(t)`` goes smoothly from 1 (accelerating) to 0 (coasting):
  ``w = (1 - tanh((t - t_c) / tau)) / 2``;
* wingbeat frequency ``f(t) = f_coast + (f_accel - f_coast) w(t)`` (about 9 -> 11 Hz) and the
  wing phase ``phi(t) = 2 pi * integral f dt``, so the signal stays smooth through the change;
* stroke amplitude scale ``a(t) = a_coast + (1 - a_coast) w(t)``;
* joint ``j``: ``mean_j + a(t) A_j [sin(phi + p_j) + h_j sin(2 phi + q_j)] + noise``;
* body speed from thrust against quadratic drag, ``dv/dt = k_T (a f)^2 - k_D v^2``;
  body pitch falls as speed rises and rocks with each wingbeat.
"""

from __future__ import annotations

import warnings

import numpy as np

from .motion import MotionData

# name: (mean deg, first-harmonic amplitude deg, phase rad, second-harmonic ratio, its phase rad)
# Phase 0 is the middle of the downstroke of shoulder elevation; the elbow and wrist flex during
# the upstroke (phase ~ pi) and the digits follow the wrist with a lag.
WING_JOINTS: dict[str, tuple[float, float, float, float, float]] = {
    "shoulder_elevation": (10.0, 45.0, 0.0, 0.10, 0.3),
    "shoulder_protraction": (15.0, 20.0, -np.pi / 2, 0.15, 0.0),
    "shoulder_pronation": (5.0, 15.0, np.pi / 3, 0.20, 1.0),
    "elbow_flexion": (60.0, 25.0, np.pi, 0.15, 0.5),
    "wrist_flexion": (40.0, 20.0, np.pi + 0.3, 0.20, 0.8),
    "d3_mcp_abduction": (20.0, 8.0, np.pi + 0.4, 0.10, 0.0),
    "d3_mcp_flexion": (10.0, 10.0, 0.5, 0.25, 1.2),
    "d4_mcp_abduction": (35.0, 10.0, np.pi + 0.5, 0.10, 0.2),
    "d4_mcp_flexion": (12.0, 10.0, 0.6, 0.25, 1.4),
    "d5_mcp_abduction": (55.0, 12.0, np.pi + 0.6, 0.10, 0.4),
    "d5_mcp_flexion": (15.0, 12.0, 0.7, 0.25, 1.6),
    "d3_phalanx_flexion": (10.0, 8.0, 0.9, 0.30, 2.0),
    "d4_phalanx_flexion": (12.0, 9.0, 1.0, 0.30, 2.2),
    "d5_phalanx_flexion": (15.0, 10.0, 1.1, 0.30, 2.4),
}
CHANNELS = [*WING_JOINTS, "body_pitch"]

F_ACCEL, F_COAST = 11.0, 9.0  # Hz
A_COAST = 0.55  # stroke amplitude while coasting, relative to accelerating
A_STROKE = np.deg2rad(WING_JOINTS["shoulder_elevation"][1])  # rad, half the stroke angle
# thrust ~ (stroke velocity)^2 = (a * 2 A_STROKE * f)^2, in (rad/s)^2; drag ~ v^2
K_THRUST, K_DRAG, V0 = 0.018, 0.15, 1.5  # m/s^2 per (rad/s)^2, 1/m, m/s


def synthetic_bat_flight(
    n_frames: int = 400,
    frame_rate: float = 120.0,
    seed: int = 0,
    noise: float = 0.5,
    *,
    accel_fraction: float = 0.4,
) -> MotionData:
    """Generate one synthetic bat flight: accelerating, then coasting.

    Args:
        n_frames: number of frames ``T`` (>= 2).
        frame_rate: Hz; at 120 a wingbeat spans about 11-13 frames.
        seed: seeds ``np.random.default_rng``: the start phase, a +-2 % frequency jitter and the
            noise. The same seed gives the same data.
        noise: standard deviation of the i.i.d. Gaussian noise added to every angle, degrees.
        accel_fraction: fraction of the flight spent accelerating before coasting begins.
    Returns:
        MotionData with one ``(T, 15)`` sequence of angles in degrees and ``meta``:
        ``phase`` ``(T,)`` str "accelerating"/"coasting", ``body_speed`` ``(T,)`` m/s,
        ``wingbeat_hz`` ``(T,)`` instantaneous frequency, ``wing_phase`` ``(T,)`` rad (unwrapped),
        ``amplitude_scale`` ``(T,)``, ``transition_frame`` (first coasting frame), ``units``.
    """
    if int(n_frames) != n_frames or n_frames < 2:
        raise ValueError(f"n_frames must be an int >= 2, got {n_frames!r}")
    if not frame_rate > 0:
        raise ValueError(f"frame_rate must be > 0, got {frame_rate!r}")
    if not noise >= 0:
        raise ValueError(f"noise must be >= 0 degrees, got {noise!r}")
    if not 0 < accel_fraction < 1:
        raise ValueError(f"accel_fraction must be in (0, 1), got {accel_fraction!r}")
    if frame_rate < 4 * F_ACCEL * 1.02:
        warnings.warn(
            f"frame_rate={frame_rate} Hz aliases the second harmonic (up to {2 * F_ACCEL:.0f} Hz)",
            stacklevel=2,
        )
    n_frames = int(n_frames)
    rng = np.random.default_rng(seed)
    phi0 = rng.uniform(0.0, 2 * np.pi)
    jitter = 1.0 + rng.uniform(-0.02, 0.02)

    dt = 1.0 / frame_rate
    t = np.arange(n_frames) * dt
    t_c = accel_fraction * n_frames * dt
    tau = max(0.06 * n_frames * dt, 2 * dt)
    effort = 0.5 * (1.0 - np.tanh((t - t_c) / tau))
    freq = jitter * (F_COAST + (F_ACCEL - F_COAST) * effort)
    # trapezoidal integral of the frequency: a smooth phase even while f changes
    phase = phi0 + 2 * np.pi * np.concatenate([[0.0], np.cumsum(0.5 * (freq[1:] + freq[:-1]) * dt)])
    amp = A_COAST + (1.0 - A_COAST) * effort

    speed = np.empty(n_frames)
    speed[0] = V0
    for k in range(1, n_frames):  # explicit Euler: thrust from the stroke, quadratic drag
        v = speed[k - 1]
        speed[k] = v + dt * (K_THRUST * (amp[k] * 2 * A_STROKE * freq[k]) ** 2 - K_DRAG * v * v)

    angles = np.empty((n_frames, len(CHANNELS)))
    for j, (mean, a1, p1, h2, p2) in enumerate(WING_JOINTS.values()):
        angles[:, j] = mean + amp * a1 * (np.sin(phase + p1) + h2 * np.sin(2 * phase + p2))
    # body pitch (deg): nose-up at low speed, rocking with the wingbeat
    angles[:, -1] = 35.0 - 4.0 * speed + 3.0 * amp * np.sin(phase + np.pi / 4)
    angles += noise * rng.standard_normal(angles.shape)

    coasting = t >= t_c
    labels = np.where(coasting, "coasting", "accelerating")
    return MotionData(
        sequences=[angles],
        channels=list(CHANNELS),
        source="synthetic:bat",
        frame_rate=frame_rate,
        frame_index=[np.arange(n_frames)],
        meta={
            "phase": labels,
            "body_speed": speed,
            "wingbeat_hz": freq,
            "wing_phase": phase,
            "amplitude_scale": amp,
            "transition_frame": int(np.argmax(coasting)) if coasting.any() else n_frames,
            "units": "deg",
            "seed": seed,
        },
    )

