"""Sensor models: sample clocks, force-torque physics, and camera output.

Clocks have jitter, drops, duplicates and reordering; the force-torque sensor feels the
load and contacts; a camera adds noise, vignetting, exposure flicker, depth noise and holes.

Every messiness here stays inside the default validation thresholds (gaps of at most 3
periods, no backwards step beyond one swapped pair, jitter well under half a period) so
that a clean episode is accepted; faults push past them deliberately elsewhere.
"""

from __future__ import annotations

import numpy as np

from tasks.simulate.trajectory import Plan, sample
from tasks.vocab import NS_PER_S

GRAVITY = np.array([0.0, 0.0, -9.81])


def periodic_ns(
    rng: np.random.Generator,
    start_ns: int,
    stop_ns: int,
    rate_hz: float,
    jitter_sd_ns: float,
    jitter_max_ns: float,
) -> np.ndarray:
    """Nominal-rate sample times with bounded Gaussian jitter (never reordering samples).

    Returns:
        (N,) int64 ns in [start_ns, stop_ns].
    """
    period = NS_PER_S / rate_hz
    n = int((stop_ns - start_ns) // period) + 1
    jitter = np.clip(rng.normal(0.0, jitter_sd_ns, n), -jitter_max_ns, jitter_max_ns)  # (N,)
    return (start_ns + np.round(np.arange(n) * period + jitter)).astype(np.int64)


def drop_mask(rng: np.random.Generator, n: int, count: int, pair: bool = False, margin: int = 5) -> np.ndarray:
    """Keep-mask losing ``count`` isolated samples (and one pair if ``pair``), never at the ends.

    Dropped samples are kept apart, so the longest gap is 2 periods (3 with a pair).
    """
    keep = np.ones(n, dtype=bool)
    if n <= 2 * margin + 4 * (count + 2):
        return keep
    slots = rng.choice(np.arange(margin, n - margin - 2, 4), size=count + int(pair), replace=False)
    keep[slots] = False
    if pair:
        keep[slots[-1] + 1] = False
    return keep


def arrival_order(rng: np.random.Generator, n: int, duplicate: bool, swap: bool) -> np.ndarray:
    """Indices in the order samples reach the logger: maybe one delivered twice, one pair swapped.

    Returns:
        (M,) int64 indices into the clean stream, M = n or n + 1.
    """
    idx = np.arange(n)
    if swap and n > 20:
        i = int(rng.integers(10, n - 10))
        idx[i], idx[i + 1] = idx[i + 1], idx[i]
    if duplicate and n > 20:
        i = int(rng.integers(10, n - 10))
        idx = np.insert(idx, i + 1, idx[i])
    return idx


def ft_truth(plan: Plan, T_flange: np.ndarray, p_tcp: np.ndarray, mass: float, rng: np.random.Generator) -> np.ndarray:
    """Noise-free wrench on the flange sensor over the dense grid, sensor frame, no zero offset.

    The carried object's weight and inertia, plus the contact transients a real gripper
    feels: fingers ringing as they close on the object, the impact and push when it is set
    down, and the release.

    Args:
        plan: the episode truth (1 kHz grid).
        T_flange: (M, 4, 4) sensor (= flange) pose at every 10th grid sample (100 Hz).
        p_tcp: (M, 3) TCP position at the same samples (the grasped object's centre).
        mass: object mass, kg.
        rng: contact magnitudes.

    Returns:
        (N, 6) [fx, fy, fz, tx, ty, tz] in N and N·m.
    """
    t = plan.t
    t_sub = t[::10][: T_flange.shape[0]]  # (M,)
    acc = np.gradient(np.gradient(p_tcp, t_sub, axis=0), t_sub, axis=0)  # (M, 3) m/s^2
    acc = sample(t_sub, acc, t)  # (N, 3)
    lever = sample(t_sub, p_tcp - T_flange[:, :3, 3], t)  # (N, 3) sensor origin -> object centre
    f_world = plan.load[:, None] * mass * (GRAVITY[None, :] - acc)  # (N, 3) object on the hand
    t_set = plan.phases["lower"][1]
    push = rng.uniform(4.0, 10.0)
    impact = push * (
        1.2 * np.exp(-(((t - t_set) / 0.025) ** 2))
        + 0.5 * np.clip((t - t_set + 0.04) / 0.04, 0, 1) * (1 - np.clip((t - plan.phases["retreat"][0]) / 0.12, 0, 1))
    )
    f_world[:, 2] += impact  # the pad pushes the held object (and the hand) up
    nearest = np.clip(np.round(t / 0.01).astype(int), 0, T_flange.shape[0] - 1)
    R = T_flange[nearest, :3, :3]  # (N, 3, 3) base <- sensor
    f_s = np.einsum("nji,nj->ni", R, f_world)  # R^T f
    tau_s = np.einsum("nji,nj->ni", R, np.cross(lever, f_world))
    tg = plan.t[plan.grasp_index]
    dt = np.clip(t - tg, 0.0, None)
    ring = rng.uniform(1.5, 4.0) * np.exp(-dt / 0.04) * np.sin(2 * np.pi * 18.0 * dt) * (t >= tg)
    f_s[:, 1] += ring  # fingers closing slightly off-centre shove the hand sideways
    tau_s[:, 0] += 0.1034 * ring
    return np.concatenate([f_s, tau_s], axis=1)


def ft_measure(
    rng: np.random.Generator, clean: np.ndarray, s: np.ndarray, zero_offset: np.ndarray, ft_range: np.ndarray
) -> np.ndarray:
    """Raw sensor readings: offset, white noise, mains hum and thermal drift, clipped at range.

    Args:
        rng: noise.
        clean: (N, 6) the wrench at the sample times.
        s: (N,) sample times, seconds from the episode start (for hum and drift).
        zero_offset: (6,) the constant bias the calibration lists.
        ft_range: (6,) saturation level of the sensor.

    Returns:
        (N, 6) float64.
    """
    sd = np.array([0.06, 0.06, 0.08, 0.003, 0.003, 0.002])
    hum = 0.03 * np.sin(2 * np.pi * 50.0 * s + rng.uniform(0, 2 * np.pi))  # (N,)
    drift = np.outer(s, rng.uniform(-0.02, 0.02, 6) * np.array([1, 1, 1, 0.02, 0.02, 0.02]))  # (N, 6)
    raw = clean + zero_offset + rng.normal(0.0, 1.0, clean.shape) * sd + drift
    raw[:, :3] += hum[:, None]
    return np.clip(raw, -ft_range, ft_range)


def vignette(side: int, strength: float) -> np.ndarray:
    """Radial fall-off of a cheap lens, (H, W) in (0, 1]."""
    v, u = np.mgrid[0:side, 0:side] / max(side - 1, 1) - 0.5
    return 1.0 - strength * (u * u + v * v) / 0.5


def finish_rgb(
    rng: np.random.Generator,
    color: np.ndarray,
    tint: tuple[float, float, float],
    vignetting: float,
    dark_frames: int = 0,
) -> np.ndarray:
    """Sensor output from clean renders: white balance, vignetting, exposure flicker, noise.

    Args:
        rng: noise.
        color: (F, H, W, 3) float linear 0..255 renders.
        tint: (3,) per-channel gain of this camera's white balance.
        vignetting: radial fall-off strength.
        dark_frames: leading frames still dark while the sensor starts (near-black, not zero).

    Returns:
        (F, H, W, 3) uint8 RGB.
    """
    f = color.shape[0]
    exposure = 1.0 + 0.012 * rng.standard_normal(f) + 0.02 * np.sin(np.linspace(0, rng.uniform(1, 3), f))  # (F,)
    vig = vignette(color.shape[1], vignetting).astype(np.float32)  # (H, W)
    gain = np.asarray(tint, np.float32)[None, None, :] * vig[:, :, None]  # (H, W, 3)
    img = color.astype(np.float32, copy=True)  # (F, H, W, 3)
    img *= gain
    img *= exposure.astype(np.float32)[:, None, None, None]
    img[:dark_frames] *= 0.004
    sd = np.sqrt(np.float32(3.0) + np.float32(0.05) * img)  # read noise plus shot noise
    sd *= rng.standard_normal(img.shape, dtype=np.float32)
    img += sd
    img += np.float32(0.5)  # round to nearest on the cast below
    np.clip(img, 0, 255, out=img)
    return img.astype(np.uint8)


def finish_depth(
    rng: np.random.Generator, depth_m: np.ndarray, hole_fraction: float, scale: float, max_range_m: float
) -> np.ndarray:
    """Depth sensor output: noise growing with distance, holes at edges and in speckles.

    Args:
        rng: noise.
        depth_m: (F, H, W) float camera-frame z, inf or 0 where nothing was hit.
        hole_fraction: share of pixels lost to speckle (edge holes come on top).
        scale: metres per unit.
        max_range_m: no return beyond this.

    Returns:
        (F, H, W) uint16, 0 = no return.
    """
    z = np.where(np.isfinite(depth_m), depth_m, 0.0)
    noisy = z + rng.standard_normal(z.shape, dtype=np.float32) * (0.0006 + 0.0012 * z * z)
    # Stereo matching fails across depth discontinuities: lose some pixels on the far side of an edge.
    # The threshold grows with distance so grazing views of the table are not edges.
    jump = np.zeros(z.shape, dtype=bool)
    jump[:, :, 1:] |= (z[:, :, 1:] - z[:, :, :-1]) > np.maximum(0.04, 0.06 * z[:, :, 1:])
    jump[:, 1:, :] |= (z[:, 1:, :] - z[:, :-1, :]) > np.maximum(0.04, 0.06 * z[:, 1:, :])
    edge = jump & (rng.random(z.shape, dtype=np.float32) < 0.6)
    seeds = rng.random(z.shape, dtype=np.float32) < hole_fraction / 3.0
    speckle = seeds.copy()
    speckle[:, :, 1:] |= seeds[:, :, :-1]
    speckle[:, 1:, :] |= seeds[:, :-1, :]  # small blobs, like specular dropouts
    hole = edge | speckle | (z <= 0) | (z > max_range_m)
    units = np.rint(noisy / scale)
    return np.where(hole, 0, np.clip(units, 1, 65535)).astype(np.uint16)
