"""A small vectorised ray-cast renderer: z-buffered spheres, oriented boxes, capsules, a table.

Rays are precomputed per camera (pinhole K, pixel centres at integer coordinates, the
OpenCV convention), so a pixel's depth is the camera-frame z of what it sees and a point
projected with K lands on the pixel that renders it. Distances along unit rays ("range")
are what the z-buffer compares; ``depth = range * zfac`` converts at the end.

Static scenery (table, floor, wall, robot base column, target pad) is rendered once per
static camera per episode; moving parts are ray-cast only inside their projected bounding
rectangle, which keeps a frame at ~1 ms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NEAR = 1e-3
LIGHT = np.array([0.35, 0.25, 1.0]) / np.linalg.norm([0.35, 0.25, 1.0])  # towards the ceiling lamp
AMBIENT, DIFFUSE = 0.42, 0.58
TABLE_X, TABLE_Y = (-0.45, 1.05), (-0.80, 0.80)
FLOOR_Z, WALL_X = -0.76, -0.95


@dataclass(frozen=True)
class Sphere:
    """A shaded sphere (the gripper marker)."""

    center: np.ndarray  # (3,) world
    radius: float
    albedo: tuple[float, float, float]


@dataclass(frozen=True)
class Box:
    """An oriented box: pose of its centre and half extents along its own axes."""

    T: np.ndarray  # (4, 4) world pose of the box centre
    half: np.ndarray  # (3,)
    albedo: tuple[float, float, float]


@dataclass(frozen=True)
class Capsule:
    """A segment swept by a sphere (robot links)."""

    a: np.ndarray  # (3,)
    b: np.ndarray  # (3,)
    radius: float
    albedo: tuple[float, float, float]


Primitive = Sphere | Box | Capsule


@dataclass(frozen=True)
class TableLook:
    """Surface appearance of the table (per rig)."""

    colors: tuple[tuple[float, float, float], tuple[float, float, float]]
    checker_m: float


@dataclass(frozen=True)
class Rays:
    """A camera pose's rays in the world frame."""

    o: np.ndarray  # (3,) camera centre
    d: np.ndarray  # (H, W, 3) unit directions
    R: np.ndarray  # (3, 3) camera-to-world rotation


@dataclass
class Layer:
    """A rendered image in progress: nearest range, color, and which pixels see the ground."""

    rng: np.ndarray  # (H, W) float64 range along the unit ray, inf = nothing
    color: np.ndarray  # (H, W, 3) float64 linear 0..255
    ground_xy: np.ndarray  # (H, W, 2) world xy of the table/pad hit (for blob shadows)
    ground: np.ndarray  # (H, W) float64 1 where table or pad is the nearest surface

    def copy(self) -> Layer:
        """An independent copy (the static background is reused by every frame)."""
        return Layer(self.rng.copy(), self.color.copy(), self.ground_xy, self.ground.copy())


def pixel_rays(K: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the camera frame for every pixel centre.

    Returns:
        (dirs (H, W, 3) float64 unit, zfac (H, W) float64 = camera z per unit range).
    """
    v, u = np.mgrid[0:side, 0:side].astype(np.float64)  # (H, W) each
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)  # (H, W, 3)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    return d, d[..., 2].copy()


def shade(albedo: np.ndarray | tuple[float, float, float], n: np.ndarray) -> np.ndarray:
    """Lambert plus ambient; ``n`` (P, 3) unit normals -> (P, 3) colors."""
    lam = np.maximum(n @ LIGHT, 0.0)  # (P,)
    return np.asarray(albedo, dtype=np.float64)[None, :] * (AMBIENT + DIFFUSE * lam)[:, None]


def intersect(prim: Primitive, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hit of rays ``o + t d`` (unit ``d`` (P, 3)) with a primitive.

    Returns:
        (t (P,) range, inf where missed; n (P, 3) outward unit normal at the hit).
    """
    if isinstance(prim, Sphere):
        oc = o - prim.center  # (3,)
        b = d @ oc  # (P,)
        disc = b * b - (oc @ oc - prim.radius**2)
        t = -b - np.sqrt(np.maximum(disc, 0.0))
        t = np.where((disc > 0) & (t > NEAR), t, np.inf)
        n = (o + np.where(np.isfinite(t), t, 0.0)[:, None] * d - prim.center) / prim.radius  # (P, 3)
        return t, n
    if isinstance(prim, Box):
        R, c = prim.T[:3, :3], prim.T[:3, 3]
        ob = (o - c) @ R  # (3,) ray origin in the box frame
        db = d @ R  # (P, 3)
        db = np.where(np.abs(db) < 1e-12, 1e-12, db)
        t1, t2 = (-prim.half - ob) / db, (prim.half - ob) / db  # (P, 3)
        tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
        tmin, tmax = tn.max(axis=1), tf.min(axis=1)  # (P,)
        axis = tn.argmax(axis=1)  # (P,) the slab entered last is the face hit
        t = np.where((tmax >= tmin) & (tmin > NEAR), tmin, np.inf)
        nb = np.zeros_like(db)
        rows = np.arange(d.shape[0])
        nb[rows, axis] = -np.sign(db[rows, axis])
        return t, nb @ R.T
    return _capsule(prim, o, d)


def _capsule(cap: Capsule, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # Inigo Quilez's ray-capsule test: infinite cylinder first, then the end cap on that side.
    ba, oa = cap.b - cap.a, o - cap.a  # (3,)
    baba, baoa, oaoa = ba @ ba, oa @ ba, oa @ oa
    bard, rdoa = d @ ba, d @ oa  # (P,)
    A = baba - bard * bard
    B = baba * rdoa - baoa * bard
    C = baba * oaoa - baoa * baoa - cap.radius**2 * baba
    h = B * B - A * C
    with np.errstate(divide="ignore", invalid="ignore"):
        t_body = (-B - np.sqrt(np.maximum(h, 0.0))) / np.where(np.abs(A) < 1e-12, 1e-12, A)
    y = baoa + t_body * bard
    body = (h >= 0) & (y > 0) & (y < baba) & (t_body > NEAR)
    oc = np.where((y <= 0)[:, None], oa[None, :], (o - cap.b)[None, :])  # (P, 3)
    bb = np.einsum("ij,ij->i", d, oc)
    hh = bb * bb - (np.einsum("ij,ij->i", oc, oc) - cap.radius**2)
    t_cap = -bb - np.sqrt(np.maximum(hh, 0.0))
    cap_ok = (h >= 0) & (hh > 0) & (t_cap > NEAR)
    t = np.where(body, t_body, np.where(cap_ok, t_cap, np.inf))
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d  # (P, 3)
    s = np.minimum(np.maximum(((p - cap.a) @ ba) / baba, 0.0), 1.0)
    n = (p - cap.a - s[:, None] * ba) / cap.radius
    return t, n


def _corners(prim: Primitive) -> np.ndarray:
    """(8, 3) world points whose convex hull contains the primitive."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    if isinstance(prim, Box):
        return (signs * prim.half) @ prim.T[:3, :3].T + prim.T[:3, 3]
    if isinstance(prim, Sphere):
        return prim.center + signs * prim.radius
    lo = np.minimum(prim.a, prim.b) - prim.radius
    hi = np.maximum(prim.a, prim.b) + prim.radius
    return np.where(signs > 0, hi, lo)


class CameraView:
    """Precomputed rays of one pinhole camera; renders layers from a camera pose."""

    def __init__(self, K: np.ndarray, side: int):
        """Precompute unit rays for ``K`` at a ``side`` x ``side`` image."""
        self.K, self.side = K, side
        self.dirs_cam, self.zfac = pixel_rays(K, side)  # (H, W, 3), (H, W)

    def rays(self, T_world_cam: np.ndarray) -> Rays:
        """The camera's rays in the world frame at pose ``T_world_cam`` (4, 4)."""
        R = T_world_cam[:3, :3].copy()
        return Rays(T_world_cam[:3, 3].copy(), self.dirs_cam @ R.T, R)

    def background(self, rays: Rays, table: TableLook, statics: list[Primitive]) -> Layer:
        """Table, floor, back wall and static primitives seen along ``rays``."""
        o, d = rays.o, rays.d
        with np.errstate(divide="ignore", invalid="ignore"):
            t_table = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)  # (H, W)
            t_floor = np.where(d[..., 2] < 0, (FLOOR_Z - o[2]) / d[..., 2], np.inf)
            t_wall = np.where(d[..., 0] < 0, (WALL_X - o[0]) / d[..., 0], np.inf)
        p_table = o + np.where(np.isfinite(t_table), t_table, 0.0)[..., None] * d  # (H, W, 3)
        on_table = (
            np.isfinite(t_table)
            & (p_table[..., 0] > TABLE_X[0])
            & (p_table[..., 0] < TABLE_X[1])
            & (np.abs(p_table[..., 1]) < TABLE_Y[1])
        )
        t_table = np.where(on_table, t_table, np.inf)
        rng = np.minimum(np.minimum(t_table, t_floor), t_wall)  # (H, W)
        color = np.full(rng.shape + (3,), 118.0)  # (H, W, 3) dim hall where nothing is in range
        color[t_wall == rng] = (188.0, 182.0, 168.0)
        floor = np.isfinite(t_floor) & (t_floor == rng)
        color[floor] = (66.0, 68.0, 72.0)
        color[on_table & (t_table == rng)] = table_texture(p_table[on_table & (t_table == rng)], table)
        lit = AMBIENT + DIFFUSE * LIGHT[2]
        color[floor | on_table] *= lit
        layer = Layer(rng, color, p_table[..., :2].copy(), (on_table & (t_table == rng)).astype(np.float64))
        for prim in statics:
            self.draw(layer, rays, prim, ground=isinstance(prim, Box))
        return layer

    def draw(self, layer: Layer, rays: Rays, prim: Primitive, ground: bool = False) -> None:
        """Z-buffer one primitive into ``layer``, ray-casting only its projected rectangle.

        ``ground`` marks its pixels as receiving blob shadows (the target pad).
        """
        o, d = rays.o, rays.d
        rect = self._rect(prim, rays)
        if rect is None:
            return
        v0, v1, u0, u1 = rect
        sub_d = d[v0:v1, u0:u1].reshape(-1, 3)  # (P, 3)
        t, n = intersect(prim, o, sub_d)
        t = t.reshape(v1 - v0, u1 - u0)
        sub_rng = layer.rng[v0:v1, u0:u1]  # views: writes land in the layer
        hit = t < sub_rng
        if not hit.any():
            return
        sub_rng[hit] = t[hit]
        layer.color[v0:v1, u0:u1][hit] = shade(prim.albedo, n.reshape(v1 - v0, u1 - u0, 3)[hit])
        layer.ground[v0:v1, u0:u1][hit] = 1.0 if ground else 0.0
        if ground:
            p = o + t[hit][:, None] * d[v0:v1, u0:u1][hit]  # (M, 3)
            layer.ground_xy = layer.ground_xy.copy()
            layer.ground_xy[v0:v1, u0:u1][hit] = p[:, :2]

    def _rect(self, prim: Primitive, rays: Rays) -> tuple[int, int, int, int] | None:
        pc = (_corners(prim) - rays.o) @ rays.R  # (8, 3) camera frame
        if (pc[:, 2] < 0.02).any():
            return 0, self.side, 0, self.side  # a corner behind the camera: cast the whole image
        u = self.K[0, 0] * pc[:, 0] / pc[:, 2] + self.K[0, 2]
        v = self.K[1, 1] * pc[:, 1] / pc[:, 2] + self.K[1, 2]
        u0, u1 = max(0, int(np.floor(u.min())) - 1), min(self.side, int(np.ceil(u.max())) + 2)
        v0, v1 = max(0, int(np.floor(v.min())) - 1), min(self.side, int(np.ceil(v.max())) + 2)
        return (v0, v1, u0, u1) if (u1 > u0 and v1 > v0) else None


def apply_shadows(layer: Layer, blobs: list[tuple[np.ndarray, float, float]]) -> None:
    """Darken the ground under hovering things: ``(point (3,), sigma_m, strength)`` soft blobs.

    A blob shadow is cheap and reads right at this resolution; cast shadows would double
    the ray count.
    """
    if not blobs:
        return
    gx, gy = layer.ground_xy[..., 0], layer.ground_xy[..., 1]  # (H, W) each
    dark = np.zeros(layer.rng.shape)  # (H, W)
    for p, sigma, strength in blobs:
        c = p[:2] - p[2] * LIGHT[:2] / LIGHT[2]  # where the lamp's ray through p meets the table
        d2 = (gx - c[0]) ** 2 + (gy - c[1]) ** 2
        dark += strength * np.exp(d2 * (-0.5 / (sigma * sigma)))
    layer.color *= (1.0 - np.minimum(dark, 0.7) * layer.ground)[..., None]


def table_texture(p: np.ndarray, table: TableLook) -> np.ndarray:
    """Checker texture with a little grain and lamp fall-off; ``p`` (P, 3) -> (P, 3) albedo."""
    a, b = np.asarray(table.colors[0]), np.asarray(table.colors[1])
    cell = (np.floor(p[:, 0] / table.checker_m) + np.floor(p[:, 1] / table.checker_m)) % 2  # (P,)
    base = np.where(cell[:, None] > 0, b, a)  # (P, 3)
    grain = 1.0 + 0.035 * np.sin(41.0 * p[:, 0] + 7.0 * np.sin(13.0 * p[:, 1])) * np.sin(29.0 * p[:, 1])
    falloff = 1.0 - 0.18 * np.clip(((p[:, 0] - 0.5) ** 2 + p[:, 1] ** 2) / 0.6, 0.0, 1.0)
    return base * (grain * falloff)[:, None]
