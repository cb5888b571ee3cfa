"""Procedural scenes for the demo and the benchmarks: geometry, texture and a renderer.

Everything is offline and deterministic: a scene is a fixed function of its seed, and
rendering is Open3D ray casting. The world frame is z up, in metres ("GT units");
cameras follow COLMAP (x right, y down, z forward, ``cam_from_world`` a 3x4 ``[R | t]``,
pixel centres at +0.5); depth is z-depth, float32, 0 = no surface.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Lighting", "Renderer", "SceneMesh", "SCENE_KINDS", "look_at", "make_scene", "procedural_scene",
           "render_depth", "shade", "solid_noise"]

#: The default light direction (world frame, towards the light).
LIGHT = (0.35, -0.45, 0.82)


# --------------------------------------------------------------------------- texture


def _hash3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, salt: int) -> np.ndarray:
    """Integer lattice hash -> uniform float32 values in [0, 1). Inputs int arrays, same shape."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint32) * np.uint32(0x8DA6B343)
             ^ iy.astype(np.uint32) * np.uint32(0xD8163841)
             ^ iz.astype(np.uint32) * np.uint32(0xCB1AB31F)
             ^ np.uint32((salt * 0x9E3779B9) & 0xFFFFFFFF))
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x2C1B3C6D)
        h ^= h >> np.uint32(12)
        h *= np.uint32(0x297A2D39)
        h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def _value_noise(p: np.ndarray, salt: int) -> np.ndarray:
    """Trilinear value noise with smoothstep fade at lattice spacing 1.

    Parameters
    ----------
    p : (N, 3) float positions in lattice units.

    Returns
    -------
    (N,) float32 values in [0, 1].
    """
    f = np.floor(p)
    i = f.astype(np.int64)
    w = (p - f).astype(np.float32)
    w = w * w * (3.0 - 2.0 * w)
    x0, y0, z0 = i[:, 0], i[:, 1], i[:, 2]
    x1, y1, z1 = x0 + 1, y0 + 1, z0 + 1
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]

    def lerp(a, b, t):
        return a + t * (b - a)

    c00 = lerp(_hash3(x0, y0, z0, salt), _hash3(x1, y0, z0, salt), wx)
    c10 = lerp(_hash3(x0, y1, z0, salt), _hash3(x1, y1, z0, salt), wx)
    c01 = lerp(_hash3(x0, y0, z1, salt), _hash3(x1, y0, z1, salt), wx)
    c11 = lerp(_hash3(x0, y1, z1, salt), _hash3(x1, y1, z1, salt), wx)
    return lerp(lerp(c00, c10, wy), lerp(c01, c11, wy), wz)


def solid_noise(points: np.ndarray, *, octaves: tuple[float, ...] = (1.5, 3.0, 6.0, 12.0, 24.0),
                salt: int = 0, falloff: float = 0.5) -> np.ndarray:
    """Multi-octave solid value noise, a fixed function of the 3D position.

    Parameters
    ----------
    points : (N, 3) positions, world frame, metres.
    octaves : lattice frequencies, cycles per metre; amplitude ~ frequency**-falloff.
    salt : selects an independent noise field.

    Returns
    -------
    (N,) float32 in about [0, 1] (normalised sum of octaves).
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    total = np.zeros(len(points), np.float32)
    norm = 0.0
    for k, freq in enumerate(octaves):
        amp = freq ** -falloff
        # a per-octave offset keeps lattice planes of different octaves apart
        total += amp * _value_noise(points * freq + 0.37 * (k + 1), salt * 131 + k)
        norm += amp
    return total / norm


@dataclass(frozen=True)
class Lighting:
    """One view's light: a directional light plus ambient, and the camera's exposure.

    Attributes
    ----------
    direction : (3,) towards the light, world frame (normalised when used).
    exposure : gain on the whole image (1 = as lit).
    ambient, diffuse : the orientation-independent and the Lambertian parts of the light.
    """

    direction: tuple = LIGHT
    exposure: float = 1.0
    ambient: float = 0.55
    diffuse: float = 0.45


def shade(points: np.ndarray, normals: np.ndarray, base_rgb: np.ndarray, strength=None,
          lighting: Lighting = Lighting()) -> np.ndarray:
    """View-independent shading: base colour x solid-noise texture x Lambert light.

    Parameters
    ----------
    points : (N, 3) surface points, world frame, metres.
    normals : (N, 3) unit surface normals, world frame (either orientation).
    base_rgb : (N, 3) base colours in [0, 1].
    strength : (N,) texture strength in [0, 1] (1 = the full high-contrast texture,
        about 0.05 = a plain, weakly textured surface); None = 1.
    lighting : :class:`Lighting` of the view.

    Returns
    -------
    (N, 3) float64 linear RGB in [0, 1].
    """
    n0 = solid_noise(points, octaves=(3.0, 7.0, 16.0, 32.0), salt=1, falloff=0.0)
    # contrast stretch around the mean -> blob-like, high-contrast structure for SIFT
    lum = 1.0 / (1.0 + np.exp(-(n0 - 0.5) * 16.0))
    tint = solid_noise(points, octaves=(1.0, 2.5), salt=2)
    texture = (0.08 + 0.92 * lum[:, None]) * (0.75 + 0.5 * tint[:, None])
    if strength is not None:
        s = np.asarray(strength, dtype=np.float64)[:, None]
        texture = (1.0 - s) * 0.55 + s * texture
    albedo = base_rgb * texture
    light = np.asarray(lighting.direction, dtype=np.float64)
    light = light / np.linalg.norm(light)
    lambert = np.abs(normals @ light)
    return np.clip(lighting.exposure * albedo * (lighting.ambient + lighting.diffuse * lambert[:, None]), 0.0, 1.0)


# --------------------------------------------------------------------------- scene


def _quad(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles of a planar quad given its 4 corners in order (4, 3)."""
    return np.asarray(corners, float), np.array([[0, 1, 2], [0, 2, 3]])


def _box(size, center, yaw) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(*size)
    v = np.asarray(m.vertices) - np.asarray(size) / 2.0
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return v @ Rz.T + np.asarray(center), np.asarray(m.triangles)


def _sphere(radius, center) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=48)
    return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.triangles)


def _cylinder(radius, height, center) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=height, resolution=64,
                                                  split=1)
    return np.asarray(m.vertices) + np.asarray(center), np.asarray(m.triangles)


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    import colorsys

    return np.array(colorsys.hsv_to_rgb(h, s, v))


def procedural_scene(seed: int = 0, *, room_half: float = 4.5, wall_height: float = 3.0):
    """The example's ground-truth geometry: a room with objects, deterministic in ``seed``.

    Parameters
    ----------
    seed : layout, sizes and colours of the objects.
    room_half : half the side of the square room, metres (floor is
        ``[-room_half, room_half]^2`` at z = 0).
    wall_height : metres.

    Returns
    -------
    open3d.geometry.TriangleMesh in the world (GT) frame, metres, with per-vertex base
    colours (the renderer multiplies them by :func:`solid_noise` texture and light).
    Objects stay within about 1.8 m of the vertical axis so that the camera ring of the
    example sees them from outside.
    """
    import open3d as o3d

    rng = np.random.default_rng(seed)
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add(vt, color):
        v, t = vt
        parts.append((v, t, np.broadcast_to(np.asarray(color, float), v.shape).copy()))

    a, hgt = room_half, wall_height
    add(_quad([[-a, -a, 0], [a, -a, 0], [a, a, 0], [-a, a, 0]]), _hsv_to_rgb(0.08, 0.35, 0.85))
    wall_hues = rng.uniform(0, 1, 4)
    for k, (p0, p1) in enumerate([((-a, -a), (a, -a)), ((a, -a), (a, a)),
                                  ((a, a), (-a, a)), ((-a, a), (-a, -a))]):
        add(_quad([[*p0, 0], [*p1, 0], [*p1, hgt], [*p0, hgt]]),
            _hsv_to_rgb(wall_hues[k], 0.45, 0.9))

    # objects: rejection-sample footprints (centre, radius) inside r < 1.8 m
    placed: list[tuple[np.ndarray, float]] = []

    def place(r_obj: float, r_max: float = 1.8) -> np.ndarray:
        for _ in range(500):
            c = rng.uniform(-r_max, r_max, 2)
            if np.linalg.norm(c) + r_obj > r_max:
                continue
            if all(np.linalg.norm(c - c2) > r_obj + r2 + 0.1 for c2, r2 in placed):
                placed.append((c, r_obj))
                return c
        raise RuntimeError("could not place an object; the layout is too crowded")

    # a free-standing panel through the middle-ish: a strong depth discontinuity
    panel = np.array([rng.uniform(1.0, 1.4), 0.08, rng.uniform(1.2, 1.7)])
    c = place(panel[0] / 2)
    add(_box(panel, [*c, panel[2] / 2], rng.uniform(0, np.pi)), _hsv_to_rgb(rng.uniform(), 0.6, 0.9))
    for _ in range(4):
        size = rng.uniform([0.3, 0.3, 0.25], [0.8, 0.8, 0.9])
        c = place(0.5 * np.hypot(size[0], size[1]))
        add(_box(size, [*c, size[2] / 2], rng.uniform(0, np.pi)),
            _hsv_to_rgb(rng.uniform(), rng.uniform(0.4, 0.8), 0.9))
    for _ in range(2):
        r = rng.uniform(0.2, 0.4)
        c = place(r)
        add(_sphere(r, [*c, r + rng.uniform(0.0, 0.3)]), _hsv_to_rgb(rng.uniform(), 0.7, 0.95))
    r, h = rng.uniform(0.15, 0.3), rng.uniform(0.6, 1.2)
    c = place(r)
    add(_cylinder(r, h, [*c, h / 2]), _hsv_to_rgb(rng.uniform(), 0.6, 0.9))

    verts, tris, cols, off = [], [], [], 0
    for v, t, col in parts:
        verts.append(v)
        tris.append(t + off)
        cols.append(col)
        off += len(v)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.concatenate(verts)),
                                     o3d.utility.Vector3iVector(np.concatenate(tris).astype(np.int32)))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.concatenate(cols))
    mesh.compute_triangle_normals()
    return mesh



@dataclass
class SceneMesh:
    """A generated scene: a triangle mesh with materials and part labels (world frame, metres).

    Attributes
    ----------
    vertices : (V, 3) float64; triangles : (F, 3) int64.
    colors : (V, 3) base colours in [0, 1].
    strength : (V,) texture strength in [0, 1] (see :func:`shade`).
    parts : (F,) int8 part label of each triangle, an index into ``part_names``.
    part_names : names of the parts (e.g. "ground", "walls", "objects").
    sky : rays that hit nothing see a sky gradient (outdoor scenes) instead of black.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    colors: np.ndarray
    strength: np.ndarray
    parts: np.ndarray
    part_names: tuple
    sky: bool = False
    info: dict = field(default_factory=dict)

    def to_open3d(self):
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                      o3d.utility.Vector3iVector(self.triangles.astype(np.int32)))
        m.vertex_colors = o3d.utility.Vector3dVector(self.colors)
        m.compute_triangle_normals()
        return m


class _Builder:
    """Collects parts of a scene: geometry, base colour, texture strength, part label."""

    def __init__(self, part_names: tuple):
        self.part_names = part_names
        self.items: list = []

    def add(self, vt, color, part: str, strength: float = 1.0) -> None:
        v, t = vt
        self.items.append((np.asarray(v, float), np.asarray(t, np.int64), np.asarray(color, float),
                           float(strength), self.part_names.index(part)))

    def build(self, sky: bool = False, **info) -> SceneMesh:
        V, F, C, S, P, off = [], [], [], [], [], 0
        for v, t, c, st, part in self.items:
            V.append(v)
            F.append(t + off)
            C.append(np.broadcast_to(c, v.shape))
            S.append(np.full(len(v), st))
            P.append(np.full(len(t), part, np.int8))
            off += len(v)
        return SceneMesh(np.concatenate(V), np.concatenate(F), np.concatenate(C), np.concatenate(S),
                         np.concatenate(P), self.part_names, sky=sky, info=info)


def _grid_quad(corners, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A planar quad split into n x n cells (so that per-vertex materials can vary)."""
    c = np.asarray(corners, float)
    u, v = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, n + 1))
    P = ((1 - u)[..., None] * (1 - v)[..., None] * c[0] + u[..., None] * (1 - v)[..., None] * c[1]
         + u[..., None] * v[..., None] * c[2] + (1 - u)[..., None] * v[..., None] * c[3]).reshape(-1, 3)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, cc, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    return P, np.concatenate([np.stack([a, b, cc], 1), np.stack([a, cc, d], 1)])


def _ring_wall(radius: float, height: float, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """A vertical cylindrical wall (no caps) around the z axis."""
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    bottom = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(segments)], 1)
    top = bottom + [0, 0, height]
    V = np.concatenate([bottom, top])
    k = np.arange(segments)
    k1 = (k + 1) % segments
    F = np.concatenate([np.stack([k, k1, segments + k1], 1), np.stack([k, segments + k1, segments + k], 1)])
    return V, F


#: Texture strength of a "weak-texture" surface (plain plaster, low-contrast ground): a
#: few grey levels of contrast, where SIFT finds only a handful of features.
WEAK = 0.15


def room_scene(seed: int, *, weak: bool = False, room_half: float = 4.5, wall_height: float = 3.0) -> SceneMesh:
    """The example's room (:func:`procedural_scene`) as a :class:`SceneMesh`.

    With ``weak``, the walls are plain and the floor is a large low-contrast tiling (one
    tile in four textured), while the objects keep their full texture.
    """
    o3d_mesh = procedural_scene(seed, room_half=room_half, wall_height=wall_height)
    V = np.asarray(o3d_mesh.vertices)
    F = np.asarray(o3d_mesh.triangles).astype(np.int64)
    C = np.asarray(o3d_mesh.vertex_colors)
    # the floor is the first 2 triangles, the walls the next 8 (see procedural_scene)
    parts = np.full(len(F), 2, np.int8)
    parts[:2], parts[2:10] = 0, 1
    strength = np.ones(len(V))
    if not weak:
        return SceneMesh(V, F, C, strength, parts, ("ground", "walls", "objects"),
                         info=dict(kind="room", room_half=room_half))
    b = _Builder(("ground", "walls", "objects"))
    a = room_half
    n = 8
    floor_v, floor_t = _grid_quad([[-a, -a, 0], [a, -a, 0], [a, a, 0], [-a, a, 0]], n)
    # per-triangle tiles: weak everywhere but a checker of textured tiles (1 in 4)
    cells = np.arange(len(floor_t)) % (n * n)
    ci, cj = cells // n, cells % n
    textured = (ci % 2 == 0) & (cj % 2 == 0)
    for tri_mask, st in ((textured, 1.0), (~textured, WEAK)):
        t = floor_t[tri_mask]
        used = np.unique(t)
        remap = -np.ones(len(floor_v), np.int64)
        remap[used] = np.arange(len(used))
        b.add((floor_v[used], remap[t]), C[0], "ground", st)
    rng = np.random.default_rng(seed + 77)
    for k, (p0, p1) in enumerate([((-a, -a), (a, -a)), ((a, -a), (a, a)), ((a, a), (-a, a)), ((-a, a), (-a, -a))]):
        b.add(_quad([[*p0, 0], [*p1, 0], [*p1, wall_height], [*p0, wall_height]]),
              _hsv_to_rgb(rng.uniform(), 0.25, 0.9), "walls", WEAK)
    obj_f = F[10:]
    used = np.unique(obj_f)
    remap = -np.ones(len(V), np.int64)
    remap[used] = np.arange(len(used))
    obj_v, obj_t, obj_c = V[used], remap[obj_f], C[used]
    scene = b.build(kind="weak_room", room_half=room_half)
    off = len(scene.vertices)
    return SceneMesh(np.concatenate([scene.vertices, obj_v]), np.concatenate([scene.triangles, obj_t + off]),
                     np.concatenate([scene.colors, obj_c]), np.concatenate([scene.strength, np.ones(len(obj_v))]),
                     np.concatenate([scene.parts, np.full(len(obj_t), 2, np.int8)]), scene.part_names,
                     info=scene.info)


def object_scene(seed: int) -> SceneMesh:
    """An object group on a ground plane, seen from a ring, with a far background wall.

    The group: a box, a sphere, a cylinder and a thin pole (6 cm wide: 2% of the group's
    3 m width) on a textured ground; a cylindrical background wall at 8 m. Weak texture
    covers the ground beyond 3 m and every other wall panel (more than 30% of the ground
    and wall area).
    """
    rng = np.random.default_rng(seed)
    b = _Builder(("ground", "walls", "objects"))
    n = 12
    g_v, g_t = _grid_quad([[-9, -9, 0], [9, -9, 0], [9, 9, 0], [-9, 9, 0]], n)
    centres = g_v[g_t].mean(1)
    inner = np.max(np.abs(centres[:, :2]), axis=1) < 3.2
    ground_rgb = _hsv_to_rgb(rng.uniform(0.05, 0.12), 0.35, 0.85)
    for tri_mask, st in ((inner, 1.0), (~inner, WEAK)):
        t = g_t[tri_mask]
        used = np.unique(t)
        remap = -np.ones(len(g_v), np.int64)
        remap[used] = np.arange(len(used))
        b.add((g_v[used], remap[t]), ground_rgb, "ground", st)
    segs = 48
    w_v, w_t = _ring_wall(8.0, 4.0, segs)
    panel = (np.arange(len(w_t)) % segs) // 4  # 12 panels of 4 segments
    wall_rgb = _hsv_to_rgb(rng.uniform(), 0.3, 0.85)
    for tri_mask, st in ((panel % 2 == 0, 1.0), (panel % 2 == 1, WEAK)):
        t = w_t[tri_mask]
        used = np.unique(t)
        remap = -np.ones(len(w_v), np.int64)
        remap[used] = np.arange(len(used))
        b.add((w_v[used], remap[t]), wall_rgb, "walls", st)
    yaw = rng.uniform(0, np.pi)
    b.add(_box([0.8, 0.6, 0.7], [-0.7, 0.4, 0.35], yaw), _hsv_to_rgb(rng.uniform(), 0.6, 0.9), "objects")
    b.add(_sphere(0.35, [0.6, 0.6, 0.35]), _hsv_to_rgb(rng.uniform(), 0.7, 0.95), "objects")
    b.add(_cylinder(0.25, 1.0, [0.3, -0.7, 0.5]), _hsv_to_rgb(rng.uniform(), 0.6, 0.9), "objects")
    b.add(_box([0.06, 0.06, 1.6], [-0.4, -0.5, 0.8], 0.3), _hsv_to_rgb(rng.uniform(), 0.7, 0.9), "objects")
    return b.build(kind="object", pole_width=0.06)


def street_scene(seed: int, length: float = 40.0) -> SceneMesh:
    """An outdoor street: a road with pavements, facades on both sides, parked boxes,
    posts and trees, and sky above (rays that miss see a sky gradient, depth 0).

    The street runs along +x from x = -2; facades at y = +-6 m, 6-12 m high, with boxes
    for balconies and recessed door frames; one facade in three is plain plaster (weak
    texture).
    """
    rng = np.random.default_rng(seed)
    b = _Builder(("ground", "facades", "objects"))
    x0, x1, half = -2.0, length, 6.0
    b.add(_grid_quad([[x0, -3.5, 0], [x1, -3.5, 0], [x1, 3.5, 0], [x0, 3.5, 0]], 8), [0.45, 0.45, 0.47],
          "ground", 0.6)
    for side in (-1, 1):
        b.add(_grid_quad([[x0, side * 3.5, 0.12], [x1, side * 3.5, 0.12], [x1, side * half, 0.12],
                          [x0, side * half, 0.12]], 8), [0.7, 0.65, 0.6], "ground", 1.0)
        x = x0
        k = 0
        while x < x1:
            w = rng.uniform(6.0, 10.0)
            h = rng.uniform(6.0, 12.0)
            xe = min(x + w, x1)
            st = WEAK if k % 3 == 2 else 1.0
            y = side * half
            # facade hues stay off the sky's blues, so that a plain facade does not read as sky
            b.add(_grid_quad([[x, y, 0], [xe, y, 0], [xe, y, h], [x, y, h]], 4),
                  _hsv_to_rgb(rng.uniform(-0.1, 0.4) % 1.0, rng.uniform(0.2, 0.5), 0.85), "facades", st)
            for _ in range(int(rng.integers(1, 4))):  # balconies
                bx, bz = rng.uniform(x + 0.8, max(xe - 0.8, x + 0.9)), rng.uniform(2.5, max(h - 1.0, 2.6))
                b.add(_box([1.4, 0.6, 0.25], [bx, y - side * 0.3, bz], 0.0), _hsv_to_rgb(rng.uniform(), 0.3, 0.8),
                      "facades")
            x, k = xe, k + 1
        for _ in range(max(3, int(round(length / 13.0)))):  # parked cars, posts, trees (3 per 40 m)
            cx = rng.uniform(2.0, x1 - 4.0)
            b.add(_box([3.8, 1.7, 1.4], [cx, side * 2.6, 0.7], 0.0), _hsv_to_rgb(rng.uniform(), 0.7, 0.8), "objects")
            px = rng.uniform(2.0, x1 - 2.0)
            b.add(_cylinder(0.07, 3.5, [px, side * 3.9, 1.75]), [0.3, 0.3, 0.32], "objects")
            tx = rng.uniform(3.0, x1 - 3.0)
            b.add(_cylinder(0.15, 2.5, [tx, side * 4.6, 1.25]), [0.45, 0.3, 0.2], "objects")
            b.add(_sphere(1.2, [tx, side * 4.6, 3.3]), [0.2, 0.55, 0.25], "objects")
    return b.build(sky=True, kind="street", length=length)


#: Scene kinds: name -> builder(seed) -> SceneMesh.
SCENE_KINDS = {
    "room": lambda seed: room_scene(seed),
    "weak_room": lambda seed: room_scene(seed, weak=True),
    "object": object_scene,
    "street": street_scene,
}


def make_scene(kind: str, seed: int) -> SceneMesh:
    """The scene of ``kind`` (:data:`SCENE_KINDS`) for ``seed``; deterministic."""
    if kind not in SCENE_KINDS:
        raise ValueError(f"unknown scene kind {kind!r}; choose one of {sorted(SCENE_KINDS)}")
    return SCENE_KINDS[kind](seed)


def look_at(center: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(3, 4) cam_from_world of a camera at ``center`` looking at ``target`` (world frame).

    COLMAP camera axes: x right, y down, z forward; ``up`` is the world's up direction.
    """
    center = np.asarray(center, float)
    f = np.asarray(target, float) - center
    f /= np.linalg.norm(f)
    r = np.cross(f, np.asarray(up, float))
    if np.linalg.norm(r) < 1e-9:
        raise ValueError("viewing direction parallel to the up vector")
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    return np.concatenate([R, (-R @ center)[:, None]], 1)



# --------------------------------------------------------------------------- rendering


class Renderer:
    """Ray-casting renderer of a coloured triangle mesh (build once, render many views).

    Parameters
    ----------
    mesh : :class:`SceneMesh`, open3d.geometry.TriangleMesh (legacy) or trimesh.Trimesh,
        world frame. Vertex colours (if any) are the base colour; grey otherwise. A
        SceneMesh also brings per-vertex texture strength and its sky.
    """

    def __init__(self, mesh):
        import open3d as o3d

        self.strength, self.sky = None, False
        if isinstance(mesh, SceneMesh):
            V, F, C = mesh.vertices, mesh.triangles, mesh.colors
            self.strength, self.sky = np.asarray(mesh.strength, np.float64), mesh.sky
        elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):  # trimesh
            V = np.asarray(mesh.vertices, np.float64)
            F = np.asarray(mesh.faces, np.int64)
            try:
                C = np.asarray(mesh.visual.vertex_colors, np.float64)[:, :3] / 255.0
            except Exception:  # pragma: no cover - trimesh without colours
                C = np.full_like(V, 0.7)
        else:
            V = np.asarray(mesh.vertices, np.float64)
            F = np.asarray(mesh.triangles, np.int64)
            C = np.asarray(mesh.vertex_colors, np.float64) if mesh.has_vertex_colors() \
                else np.full_like(V, 0.7)
        if len(F) == 0:
            raise ValueError("mesh has no triangles")
        self.vertices, self.triangles, self.colors = V, F, C
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(V.astype(np.float32)),
                                 o3d.core.Tensor(F.astype(np.uint32)))

    def cast(self, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int,
             offsets: np.ndarray) -> dict:
        """Cast one ray per pixel and sub-pixel offset.

        Parameters
        ----------
        K : (3, 3) intrinsics, pixels. cam_from_world : (3, 4) world -> camera.
        offsets : (S, 2) sub-pixel positions in [0, 1) of each ray inside its pixel
            (0.5, 0.5 = pixel centre).

        Returns
        -------
        dict of arrays shaped (S, H, W[, k]): ``depth`` (z-depth, world units, inf =
        miss), ``prim`` (triangle index), ``uv`` (barycentrics of vertices 1 and 2),
        ``normal`` (world frame), ``point`` (world frame).
        """
        import open3d as o3d

        K = np.asarray(K, np.float64)
        P = np.asarray(cam_from_world, np.float64)
        R, t = P[:, :3], P[:, 3]
        center = -R.T @ t
        cols, rows = np.meshgrid(np.arange(width), np.arange(height))
        xs = cols[None] + offsets[:, 0, None, None]
        ys = rows[None] + offsets[:, 1, None, None]
        d_cam = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1],
                          np.ones_like(xs)], -1)  # z component 1 -> t_hit is z-depth
        d_world = d_cam @ R  # = (R.T @ d_cam.T).T
        rays = np.concatenate([np.broadcast_to(center, d_world.shape), d_world], -1)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        depth = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(depth)
        point = center + d_world * np.where(hit, depth, 0.0)[..., None]
        return dict(depth=depth, prim=ans["primitive_ids"].numpy().astype(np.int64),
                    uv=ans["primitive_uvs"].numpy().astype(np.float64),
                    normal=ans["primitive_normals"].numpy().astype(np.float64),
                    point=point, hit=hit)

    def render(self, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int,
               *, supersample: int = 2, background=(0.0, 0.0, 0.0),
               lighting: Lighting = Lighting()) -> tuple[np.ndarray, np.ndarray]:
        """Render a view; see :func:`render_depth`. ``lighting`` is the view's light and exposure."""
        s = int(supersample)
        if s < 1:
            raise ValueError("supersample must be >= 1")
        g = (np.arange(s) + 0.5) / s
        offsets = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
        c = self.cast(K, cam_from_world, width, height, np.array([[0.5, 0.5]]))
        depth = np.where(c["hit"][0], c["depth"][0], 0.0).astype(np.float32)
        if s == 1:
            sub = c
        else:
            sub = self.cast(K, cam_from_world, width, height, offsets)
        hit = sub["hit"]
        rgb = np.zeros(hit.shape + (3,))
        tri = self.triangles[sub["prim"][hit]]
        uv = sub["uv"][hit]
        w = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], 1)
        base = np.einsum("nk,nkc->nc", w, self.colors[tri])
        strength = None if self.strength is None else np.einsum("nk,nk->n", w, self.strength[tri])
        rgb[hit] = shade(sub["point"][hit], sub["normal"][hit], base, strength, lighting)
        if self.sky:
            rgb[~hit] = self._sky(K, cam_from_world, offsets if s > 1 else np.array([[0.5, 0.5]]), width,
                                  height)[~hit] * lighting.exposure
        else:
            rgb[~hit] = background
        rgb = rgb.mean(0)
        rgb8 = np.clip(np.round(255.0 * rgb), 0, 255).astype(np.uint8)
        return rgb8, depth


    @staticmethod
    def _sky(K, cam_from_world, offsets, width, height) -> np.ndarray:
        """(S, H, W, 3) sky colour of each ray: a smooth gradient with the elevation."""
        P = np.asarray(cam_from_world, np.float64)
        cols, rows = np.meshgrid(np.arange(width), np.arange(height))
        xs = cols[None] + offsets[:, 0, None, None]
        ys = rows[None] + offsets[:, 1, None, None]
        d = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1) @ P[:, :3]
        elev = np.clip(d[..., 2] / np.linalg.norm(d, axis=-1), 0.0, 1.0)[..., None]
        horizon, zenith = np.array([0.80, 0.86, 0.95]), np.array([0.35, 0.55, 0.90])
        return horizon + (zenith - horizon) * np.sqrt(elev)


def render_depth(mesh_or_scene, K: np.ndarray, cam_from_world: np.ndarray, width: int,
                 height: int, *, supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Render RGB and ground-truth z-depth of a mesh from a pinhole camera.

    Parameters
    ----------
    mesh_or_scene : open3d.geometry.TriangleMesh, trimesh.Trimesh or a
        :class:`Renderer` (reuse one across views: building it costs a BVH).
    K : (3, 3) intrinsics, pixels; COLMAP convention (pixel centres at +0.5).
    cam_from_world : (3, 4) ``[R | t]``, world -> camera, camera x right, y down,
        z forward.
    width, height : image size, pixels.
    supersample : rays per pixel along each axis for the colour (anti-aliasing);
        depth is always cast through the pixel centre.

    Returns
    -------
    rgb : (H, W, 3) uint8 (the shaded values scaled to 0..255, no gamma).
    depth : (H, W) float32 z-depth in the mesh's units (camera frame z), 0 = miss.
    """
    r = mesh_or_scene if isinstance(mesh_or_scene, Renderer) else Renderer(mesh_or_scene)
    return r.render(K, cam_from_world, width, height, supersample=supersample)

