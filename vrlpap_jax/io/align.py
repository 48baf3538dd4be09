"""Time alignment of poses to camera frames, and cutting a recording into demonstrations.

Poses are SE(2) ground poses (x, y, theta) in metres and radians. Between two pose samples the
robot is assumed to move with constant body velocity (a constant-curvature arc), which is the
SE(2) geodesic: `interpolate_poses` evaluates it exactly, so a robot driving an arc is
reconstructed without error however coarse the pose samples are. Queries outside the pose data
(or inside a gap between samples longer than `max_gap_s`) are never extrapolated: they come back
marked invalid.

Host-side NumPy (bag import is I/O work, not a hot path).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vrlpap_jax.geometry import se2_between, se2_compose, se2_exp, se2_log
from vrlpap_jax.validate import above, at_least, checked


def yaw_from_quaternion(x, y, z, w) -> np.ndarray:
    """Heading (rotation about z, radians) of the quaternion (x, y, z, w) (REP 103 z-y-x order)."""
    x, y, z, w = (np.asarray(v, dtype=float) for v in (x, y, z, w))
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def interpolate_poses(times_s: np.ndarray, poses: np.ndarray, query_s: np.ndarray,
                      max_gap_s: float = np.inf, max_speed_mps: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Poses at `query_s`, interpolated along the SE(2) geodesic between the bracketing samples.

    times_s: (N,) strictly increasing seconds; poses: (N, 3) (x, y, theta); query_s: (Q,) seconds.
    Returns (Q, 3) poses (theta wrapped to [-pi, pi)) and a (Q,) bool validity: False where the
    query lies outside [times_s[0], times_s[-1]], or strictly between samples more than `max_gap_s`
    apart or implying a speed above `max_speed_mps` (an odometry reset or jump, not motion).
    Invalid rows hold NaN. The turn between two samples must be below pi (any real odometry rate).
    """
    times_s, poses = np.asarray(times_s, dtype=float), np.asarray(poses, dtype=float)
    query_s = np.asarray(query_s, dtype=float)
    if times_s.ndim != 1 or poses.shape != (len(times_s), 3):
        raise ValueError(f"times_s must be (N,) and poses (N, 3), got {times_s.shape} and {poses.shape}")
    if len(times_s) == 0:
        return np.full((len(query_s), 3), np.nan), np.zeros(len(query_s), bool)
    if np.any(np.diff(times_s) <= 0):
        raise ValueError("times_s must be strictly increasing")
    inside = (query_s >= times_s[0]) & (query_s <= times_s[-1])
    hi = np.clip(np.searchsorted(times_s, query_s, side="right"), 1, max(len(times_s) - 1, 1))
    lo = hi - 1
    if len(times_s) == 1:  # a single sample: only a query at exactly its stamp is answered
        out = np.where(inside[:, None], poses[0], np.nan)
        return out, inside
    span = times_s[hi] - times_s[lo]
    speed = np.hypot(*(poses[hi, :2] - poses[lo, :2]).T) / span
    # A query exactly at a sample is answered even next to a gap or a jump.
    valid = inside & (((span <= max_gap_s) & (speed <= max_speed_mps)) | (query_s == times_s[lo]) |
                      (query_s == times_s[hi]))
    alpha = np.clip((query_s - times_s[lo]) / span, 0.0, 1.0)
    delta = se2_log(se2_between(poses[lo], poses[hi]))
    out = se2_compose(poses[lo], se2_exp(alpha[:, None] * delta))
    return np.where(valid[:, None], out, np.nan), valid


def rate_limit(times_s: np.ndarray, max_rate_hz: float | None) -> np.ndarray:
    """Indices of a subset of `times_s` (sorted, (T,)) no denser than `max_rate_hz`.

    Greedy: keeps the first stamp, then each stamp at least 1 / max_rate_hz after the last kept
    one (a 30 Hz camera at max_rate_hz=10 keeps every third frame). None or <= 0: keep all.
    """
    times_s = np.asarray(times_s, dtype=float)
    if max_rate_hz is None or max_rate_hz <= 0 or len(times_s) == 0:
        return np.arange(len(times_s))
    # A tolerance of 1 % of the period keeps jittery 30 Hz stamps from dropping to 7.5 Hz at 10 Hz.
    period = 0.99 / max_rate_hz
    keep, last = [], -np.inf
    for i, t in enumerate(times_s):
        if t - last >= period:
            keep.append(i)
            last = t
    return np.asarray(keep, dtype=int)


@checked(above(0, "max_frame_gap_s", "max_pose_gap_s", "max_pose_speed_mps", "min_stop_s", "max_duration_s"),
         at_least(0.0, "stop_speed_mps", "stop_turn_rate_rps", "min_length_m"),
         at_least(2, "min_frames"))
@dataclasses.dataclass(frozen=True)
class SplitConfig:
    """How a recording is cut into demonstrations (vrlpap import-bag)."""

    max_frame_gap_s: float = 1.0  # frames further apart than this start a new demo (dropped frames, pauses)
    max_pose_gap_s: float = 0.5  # no pose for a frame when its bracketing pose samples are further apart
    max_pose_speed_mps: float = 5.0  # ... or imply a faster motion than this (an odometry reset or jump)
    stop_speed_mps: float = 0.05  # below this speed (and stop_turn_rate_rps) the robot counts as stopped
    stop_turn_rate_rps: float = 0.1  # turning slower than this (rad/s) while slow counts as stopped
    min_stop_s: float = 2.0  # a stop at least this long ends a demo; its frames are dropped
    min_frames: int = 10  # shorter pieces are dropped
    min_length_m: float = 0.5  # pieces whose path is shorter than this are dropped
    max_duration_s: float = 300.0  # longer pieces are cut into equal parts (frames of one demo are held in memory)


@dataclasses.dataclass(frozen=True)
class Segment:
    """Frames [indices] of one demonstration, and why the previous one ended."""

    indices: np.ndarray  # (T,) int indices into the aligned frames
    length_m: float  # path length
    reason: str  # what ended the piece before it: "start", "gap", "no pose", "stop", "length"


def moving_mask(times_s: np.ndarray, poses: np.ndarray, config: SplitConfig) -> np.ndarray:
    """(T,) bool: the robot moves at frame t (speed or turn rate above the stop thresholds).

    The velocity at frame t is the finite difference over its neighbours, so a single frame
    between two moving ones is moving too.
    """
    T = len(times_s)
    if T < 2:
        return np.ones(T, bool)
    step = se2_between(poses[:-1], poses[1:])
    dt = np.diff(times_s)
    moving_step = (np.hypot(step[:, 0], step[:, 1]) / dt > config.stop_speed_mps) | (
        np.abs(step[:, 2]) / dt > config.stop_turn_rate_rps)
    moving = np.zeros(T, bool)
    moving[:-1] |= moving_step
    moving[1:] |= moving_step
    return moving


# One pass over the timeline, one rule per split reason.
def split_segments(times_s: np.ndarray, poses: np.ndarray, pose_valid: np.ndarray,  # noqa: C901, PLR0915
                   config: SplitConfig) -> tuple[list[Segment], dict[str, int]]:
    """Cuts aligned frames into demonstrations at gaps, frames without a pose, and long stops.

    times_s: (T,) increasing frame stamps; poses: (T, 3); pose_valid: (T,) bool.
    Returns the kept segments (each >= min_frames frames and >= min_length_m of path) and counts
    of dropped frames by reason: "no pose", "stopped", "short piece".
    """
    times_s, poses, pose_valid = np.asarray(times_s, float), np.asarray(poses, float), np.asarray(pose_valid, bool)
    T = len(times_s)
    dropped = {"no pose": int(np.sum(~pose_valid)), "stopped": 0, "short piece": 0}
    # Mark stops: runs of non-moving valid frames lasting at least min_stop_s.
    keep = pose_valid.copy()
    stop_start = np.zeros(T, bool)
    valid_idx = np.flatnonzero(pose_valid)
    if len(valid_idx):
        moving = np.zeros(T, bool)
        moving[valid_idx] = moving_mask(times_s[valid_idx], poses[valid_idx], config)
        t = 0
        while t < T:
            if keep[t] and not moving[t]:
                u = t
                while u + 1 < T and keep[u + 1] and not moving[u + 1]:
                    u += 1
                if times_s[u] - times_s[t] >= config.min_stop_s:
                    keep[t:u + 1] = False
                    dropped["stopped"] += u - t + 1
                    if u + 1 < T:
                        stop_start[u + 1] = True
                t = u + 1
            else:
                t += 1
    segments: list[Segment] = []
    current: list[int] = []
    reason, next_reason = "start", "start"

    def close(reason_for_this: str):
        if not current:
            return
        whole = np.asarray(current, dtype=int)
        # Pieces longer than max_duration_s are cut into equal parts (bounded memory per demo).
        parts = max(1, int(np.ceil((times_s[whole[-1]] - times_s[whole[0]]) / config.max_duration_s)))
        edges = times_s[whole[0]] + (times_s[whole[-1]] - times_s[whole[0]]) * np.arange(1, parts) / parts
        for k, idx in enumerate(np.split(whole, np.searchsorted(times_s[whole], edges))):
            steps = np.diff(poses[idx, :2], axis=0)
            length = float(np.sum(np.hypot(steps[:, 0], steps[:, 1]))) if len(idx) > 1 else 0.0
            if len(idx) >= config.min_frames and length >= config.min_length_m:
                segments.append(Segment(indices=idx, length_m=length, reason=reason_for_this if k == 0 else "length"))
            else:
                dropped["short piece"] += len(idx)

    for t in range(T):
        if not keep[t]:
            if current:
                close(reason)
                current = []
            next_reason = "no pose" if not pose_valid[t] else "stop"
            continue
        if current and (times_s[t] - times_s[current[-1]] > config.max_frame_gap_s or stop_start[t]):
            close(reason)
            current = []
            next_reason = "stop" if stop_start[t] else "gap"
        if not current:
            reason = next_reason
        current.append(t)
    close(reason)
    return segments, dropped
