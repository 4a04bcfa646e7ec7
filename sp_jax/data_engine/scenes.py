"""Procedural tabletop RGB-D scenes: coloured boxes, cylinders and balls on a table, rendered by exact ray casting.

World frame: metres, z up, the table top is the plane z = 0. Every primitive stands on the table (boxes and
cylinders upright, boxes turned about z). The camera looks at the table from above; its frame is OpenCV's (x right,
y down, z forward). Each pixel centre (column x, row y) casts the ray `C + Z · R (x−cx)/fx, (y−cy)/fy, 1)`, so the
ray parameter of the nearest hit *is* the camera-frame depth Z: depth is exact up to the 1 mm quantisation of uint16.
Everything is vectorised over pixels; only the few primitives are looped over. Deterministic per seed.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sp_jax import geometry

# Named colours (linear-ish sRGB, 0..1); a scene never repeats a colour, so "the red box" is unique.
COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.12, 0.10),
    "green": (0.15, 0.65, 0.20),
    "blue": (0.12, 0.25, 0.85),
    "yellow": (0.92, 0.82, 0.12),
    "orange": (0.95, 0.50, 0.08),
    "purple": (0.55, 0.20, 0.70),
    "white": (0.92, 0.92, 0.90),
    "black": (0.08, 0.08, 0.09),
    "pink": (0.95, 0.55, 0.70),
    "cyan": (0.10, 0.75, 0.80),
}
SHAPES = ("box", "cylinder", "ball")
PART_TOP, PART_SIDE = 0, 1  # box top face / cylinder cap, and everything else of an object (a ball is all "side")
NO_OBJECT = -1
FLOOR_Z = -0.75  # the floor under the table, metres
TABLE_THICKNESS = 0.04


@dataclasses.dataclass(frozen=True)
class Primitive:
    """One object: `shape` in SHAPES, base centre `(x, y)` on the table, `half` = half extents (box: x, y, z;
    cylinder: radius, radius, half height; ball: radius x 3), `yaw` (boxes only, radians)."""

    shape: str
    color: str
    size_word: str
    base_xy: tuple[float, float]
    half: tuple[float, float, float]
    yaw: float = 0.0

    @property
    def caption(self) -> str:
        return f"{self.size_word} {self.color} {self.shape}"

    @property
    def center(self) -> np.ndarray:
        """World centre [3]."""
        return np.array([self.base_xy[0], self.base_xy[1], self.half[2]])


@dataclasses.dataclass(frozen=True)
class Scene:
    """A rendered scene. Arrays are [H, W]; `object_id` is the visible object's index (NO_OBJECT elsewhere)."""

    seed: int
    rgb: np.ndarray  # uint8 [H, W, 3]
    depth_mm: np.ndarray  # uint16 [H, W], 0 = no surface within range
    intrinsics: tuple[float, float, float, float]  # fx, fy, cx, cy
    cam_to_world: np.ndarray  # [4, 4]: world point = R @ camera point + t
    objects: tuple[Primitive, ...]
    object_id: np.ndarray  # int16 [H, W]
    part: np.ndarray  # int8 [H, W]: PART_TOP / PART_SIDE on objects, -1 elsewhere
    table: np.ndarray  # bool [H, W]: the table top is the visible surface
    table_half: tuple[float, float]  # table top half extents in world x, y

    @property
    def image_size(self) -> tuple[int, int]:
        """(W, H)."""
        return self.rgb.shape[1], self.rgb.shape[0]

    def mask(self, k: int) -> np.ndarray:
        """bool [H, W]: the visible pixels of object k."""
        return self.object_id == k

    def world_to_camera(self, p: np.ndarray) -> np.ndarray:
        """World points [N, 3] -> camera frame [N, 3]."""
        r, t = self.cam_to_world[:3, :3], self.cam_to_world[:3, 3]
        return (np.asarray(p, np.float64).reshape(-1, 3) - t) @ r


# ------------------------------------------------------------------------------------------------------ ray casting
# Each `_hit_*` takes the camera centre `o [3]` and ray directions `d [P, 3]` (world frame, with d·z_cam = 1 so the
# ray parameter is the depth) and returns `t [P]` (inf: no hit), world normals `[P, 3]`, part ids `[P]`.


def _hit_slab(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray vs. axis-aligned box centred at the origin (slab method): `t [P]` and the entered face's axis `[P]`.
    The camera is outside every box, so the entry parameter is the visible hit."""
    near, far = [], []
    with np.errstate(divide="ignore", invalid="ignore"):
        for i in range(3):  # per axis on contiguous columns: much faster than reductions over a stride-3 axis
            # A ray parallel to a slab it starts outside of gets t1 = t2 = ±inf of one sign, so it misses.
            t1, t2 = (-half[i] - o[i]) / d[:, i], (half[i] - o[i]) / d[:, i]
            near.append(np.fmin(t1, t2))
            far.append(np.fmax(t1, t2))
    t_in = np.maximum(np.maximum(near[0], near[1]), near[2])
    t_out = np.minimum(np.minimum(far[0], far[1]), far[2])
    hit = (t_in <= t_out) & (t_in > 0)
    axis = np.where(near[2] >= t_in, 2, np.where(near[1] >= t_in, 1, 0))
    return np.where(hit, t_in, np.inf), axis


def _rotz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _hit_box(o, d, prim: Primitive):
    rot = _rotz(prim.yaw)
    # Local frame: rotate the world by -yaw about the box centre (row vectors: x_local = x_world_rel @ rot).
    o_l, d_l = (o - prim.center) @ rot, d @ rot
    t, axis = _hit_slab(o_l, d_l, np.asarray(prim.half))
    sign = -np.sign(d_l[np.arange(len(d_l)), axis])
    normal_l = np.zeros_like(d_l)
    normal_l[np.arange(len(d_l)), axis] = sign
    part = np.where((axis == 2) & (sign > 0), PART_TOP, PART_SIDE)
    return t, normal_l @ rot.T, part


def _hit_cylinder(o, d, prim: Primitive):
    r, h = prim.half[0], 2 * prim.half[2]
    ox, oy, oz = o - np.array([prim.base_xy[0], prim.base_xy[1], 0.0])
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a = dx * dx + dy * dy
    b = 2 * (ox * dx + oy * dy)
    c = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2 * a)  # nearer root: the camera is outside the cylinder
        z_side = oz + t_side * dz
        side_ok = (disc >= 0) & (a > 0) & (t_side > 0) & (z_side >= 0) & (z_side <= h)
        t_cap = (h - oz) / dz
    cap_ok = (t_cap > 0) & ((ox + t_cap * dx) ** 2 + (oy + t_cap * dy) ** 2 <= r * r)
    t_side = np.where(side_ok, t_side, np.inf)
    t_cap = np.where(cap_ok, t_cap, np.inf)
    on_cap = t_cap <= t_side
    t = np.minimum(t_side, t_cap)
    hx, hy = ox + t_side * dx, oy + t_side * dy
    with np.errstate(invalid="ignore"):
        normal = np.where(on_cap[:, None], [0.0, 0.0, 1.0], np.stack([hx / r, hy / r, np.zeros_like(hx)], axis=1))
    return t, normal, np.where(on_cap, PART_TOP, PART_SIDE)


def _hit_ball(o, d, prim: Primitive):
    r = prim.half[0]
    oc = o - prim.center
    a = np.einsum("pi,pi->p", d, d)
    b = 2 * d @ oc
    c = oc @ oc - r * r
    disc = b * b - 4 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    t = np.where((disc >= 0) & (t > 0), t, np.inf)
    with np.errstate(invalid="ignore"):
        normal = (o + np.where(np.isfinite(t), t, 0)[:, None] * d - prim.center) / r
    return t, normal, np.full(len(d), PART_SIDE)


_HIT = {"box": _hit_box, "cylinder": _hit_cylinder, "ball": _hit_ball}


def _window(
    prim: Primitive, cam_to_world: np.ndarray, intrinsics: tuple[float, ...], size: tuple[int, int]
) -> tuple[slice, slice] | None:
    """Pixel rows / columns that can see `prim`: the projection of its bounding sphere's enclosing cube, plus one
    pixel; None when it is out of view. Conservative, so the window never changes the rendered image."""
    h, w = size
    radius = float(np.linalg.norm(prim.half))
    corners = prim.center + radius * np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    cam = (corners - cam_to_world[:3, 3]) @ cam_to_world[:3, :3]
    if np.any(cam[:, 2] <= 1e-6):  # straddles the camera plane: no finite projection, cast the whole image
        return slice(0, h), slice(0, w)
    xy = geometry.project(cam, intrinsics)
    x0, y0 = np.floor(xy.min(axis=0)).astype(int) - 1
    x1, y1 = np.ceil(xy.max(axis=0)).astype(int) + 2
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    return (slice(y0, y1), slice(x0, x1)) if x0 < x1 and y0 < y1 else None


# ---------------------------------------------------------------------------------------------------------- sampling


def _sample_objects(rng: np.random.Generator, table_half: tuple[float, float]) -> tuple[Primitive, ...]:
    """3-6 primitives with non-overlapping footprints on the table, distinct colours."""
    n = int(rng.integers(3, 7))
    colors = rng.choice(list(COLORS), size=n, replace=False)
    objects: list[Primitive] = []
    footprints: list[tuple[float, float, float]] = []  # x, y, radius
    for color in colors:
        shape = SHAPES[int(rng.integers(len(SHAPES)))]
        scale = rng.uniform(0.6, 1.6)
        if shape == "box":
            half = (0.035 * scale * rng.uniform(0.7, 1.3), 0.035 * scale * rng.uniform(0.7, 1.3), 0.03 * scale)
        elif shape == "cylinder":
            radius = 0.025 * scale
            half = (radius, radius, 0.045 * scale * rng.uniform(0.7, 1.4))
        else:
            half = (0.03 * scale,) * 3
        foot = float(np.hypot(half[0], half[1]))
        for _ in range(50):  # rejection sampling of a free spot; a crowded table just gets fewer objects
            xy = rng.uniform(-1, 1, 2) * (np.array(table_half) - foot - 0.02)
            if all(np.hypot(xy[0] - fx, xy[1] - fy) > foot + fr + 0.01 for fx, fy, fr in footprints):
                break
        else:
            continue
        size_word = "small" if scale < 0.9 else "large" if scale > 1.3 else "medium"
        yaw = float(rng.uniform(0, np.pi)) if shape == "box" else 0.0
        objects.append(Primitive(shape, str(color), size_word, (float(xy[0]), float(xy[1])), half, yaw))
        footprints.append((float(xy[0]), float(xy[1]), foot))
    return tuple(objects)


def _sample_camera(rng: np.random.Generator, size: tuple[int, int]) -> tuple[tuple[float, ...], np.ndarray]:
    """Random intrinsics (horizontal FOV 50-75°, small principal-point offset) and a look-at pose above the table."""
    h, w = size
    fov = np.deg2rad(rng.uniform(50, 75))
    fx = w / 2 / np.tan(fov / 2)
    fy = fx * rng.uniform(0.98, 1.02)
    cx, cy = w / 2 - 0.5 + rng.uniform(-0.03, 0.03) * w, h / 2 - 0.5 + rng.uniform(-0.03, 0.03) * h
    elevation, azimuth, distance = np.deg2rad(rng.uniform(35, 70)), rng.uniform(0, 2 * np.pi), rng.uniform(0.55, 0.95)
    target = np.array([*rng.uniform(-0.05, 0.05, 2), 0.0])
    eye = target + distance * np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)  # columns: camera x, y, z axes in the world
    pose[:3, 3] = eye
    return (float(fx), float(fy), float(cx), float(cy)), pose


# --------------------------------------------------------------------------------------------------------- rendering


def render(
    objects: tuple[Primitive, ...],
    intrinsics: tuple[float, float, float, float],
    cam_to_world: np.ndarray,
    size: tuple[int, int],
    table_half: tuple[float, float],
    rng: np.random.Generator,
    seed: int = 0,
) -> Scene:
    """Ray-cast the table, the floor and `objects` at `size` = (H, W); `rng` draws the light, the table's and floor's
    tint and the sensor noise of the RGB image (depth stays exact)."""
    h, w = size
    fx, fy, cx, cy = intrinsics
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    d_cam = np.stack([(cols - cx) / fx, (rows - cy) / fy, np.ones((h, w))], axis=-1)
    rot, o = cam_to_world[:3, :3], cam_to_world[:3, 3]
    d = d_cam @ rot.T  # [H, W, 3] world directions whose camera-z component is 1

    # Floor (a plane) and table (a slab whose top is z = 0) cover the whole image.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(d[..., 2] < 0, (FLOOR_Z - o[2]) / d[..., 2], np.inf)
    table_center = np.array([0.0, 0.0, -TABLE_THICKNESS / 2])
    t_table, table_axis = _hit_slab(o - table_center, d.reshape(-1, 3), np.array([*table_half, TABLE_THICKNESS / 2]))
    t_table, table_axis = t_table.reshape(h, w), table_axis.reshape(h, w)
    best_t = np.minimum(t_floor, t_table)
    on_table_slab = t_table <= t_floor
    normal = np.zeros((h, w, 3))
    normal[..., 2] = 1.0
    edge = on_table_slab & (table_axis != 2)
    normal[edge] = 0.0
    normal[edge, table_axis[edge]] = -np.sign(d[edge, table_axis[edge]])
    object_id = np.full((h, w), NO_OBJECT, np.int16)
    part = np.full((h, w), -1, np.int8)
    # Objects are small in the image: cast only the rays inside each one's projected bounding box.
    for k, prim in enumerate(objects):
        window = _window(prim, cam_to_world, intrinsics, size)
        if window is None:
            continue
        d_win = d[window]
        t, n_k, part_k = _HIT[prim.shape](o, d_win.reshape(-1, 3), prim)
        t = t.reshape(d_win.shape[:2])
        closer = t < best_t[window]
        best_t[window] = np.where(closer, t, best_t[window])
        normal[window][closer] = n_k.reshape(d_win.shape)[closer]
        part[window][closer] = part_k.reshape(t.shape)[closer]
        object_id[window][closer] = k

    hit = np.isfinite(best_t)
    z_mm = np.rint(np.where(hit, best_t, 0.0) * 1000.0)
    depth = np.where(z_mm <= np.iinfo(np.uint16).max, z_mm, 0).astype(np.uint16)  # beyond 65.535 m: no reading

    # Shading: Lambert with one directional light + ambient; the floor gets 0.5 m tiles, the table a wood-like grain.
    light = np.array([*rng.uniform(-0.6, 0.6, 2), 1.0])
    light /= np.linalg.norm(light)
    hit_x = o[0] + np.where(hit, best_t, 0.0) * d[..., 0]
    hit_y = o[1] + np.where(hit, best_t, 0.0) * d[..., 1]
    tiles = (np.floor(hit_x / 0.5) + np.floor(hit_y / 0.5)) % 2
    base = (0.35 + 0.1 * tiles)[..., None] * rng.uniform(0.8, 1.0, 3)
    wood = np.array([0.55, 0.38, 0.22]) * rng.uniform(0.8, 1.2)
    on_table = on_table_slab & (object_id == NO_OBJECT)
    grain = 1 + 0.06 * np.sin(60 * hit_x[on_table] + 8 * np.sin(9 * hit_y[on_table]))
    base[on_table] = wood * grain[:, None]
    palette = np.array([COLORS[prim.color] for prim in objects]).reshape(-1, 3)
    on_object = object_id != NO_OBJECT
    base[on_object] = palette[object_id[on_object]]
    shade = 0.35 + 0.65 * np.clip(normal @ light, 0.0, 1.0)
    color = np.where(hit[..., None], base * shade[..., None], [0.75, 0.8, 0.9])  # no surface: a pale backdrop
    noise = rng.integers(-3, 4, color.shape, dtype=np.int16)  # sensor noise, ±3 levels
    rgb = np.clip(np.rint(color * 255).astype(np.int16) + noise, 0, 255).astype(np.uint8)

    return Scene(
        seed=seed,
        rgb=rgb,
        depth_mm=depth,
        intrinsics=intrinsics,
        cam_to_world=cam_to_world,
        objects=objects,
        object_id=object_id,
        part=part,
        table=on_table & (table_axis == 2),
        table_half=table_half,
    )


def make_scene(seed: int, size: tuple[int, int] = (256, 256)) -> Scene:
    """The scene of `seed` at `size` = (H, W): the same seed always gives the same arrays."""
    if size[0] < 8 or size[1] < 8:
        raise ValueError(f"scene size must be at least 8x8 pixels, got {size}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5CE7E]))
    table_half = (float(rng.uniform(0.3, 0.45)), float(rng.uniform(0.25, 0.4)))
    objects = _sample_objects(rng, table_half)
    intrinsics, pose = _sample_camera(rng, size)
    geometry.check_intrinsics(intrinsics)
    return render(objects, intrinsics, pose, size, table_half, rng, seed=seed)
