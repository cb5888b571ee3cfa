"""Marching cubes over the voxel blocks of a TSDF grid (numba, both cores).

Open3D's ``VoxelBlockGrid.extract_triangle_mesh`` spends about 80 ns per voxel of every
allocated block on the CPU, and 16 bytes per voxel of scratch; most voxels of a block
lie outside the truncation band and carry no surface. :func:`extract_block_mesh` reads the
grid's own tsdf and weight arrays (no copy) and makes the same surface:

* a cube (the 8 voxels ``(x, y, z) + {0, 1}^3``) is meshed only where all 8 corners exist
  and have a weight strictly above the threshold, and a corner is inside where its tsdf
  is negative (Open3D's rules);
* each vertex lies on a voxel edge whose ends differ in sign, owned by the edge's lower
  voxel, at ``voxel_size * (x + t)`` along the edge with ``t = -tsdf_0 / (tsdf_1 -
  tsdf_0)``, in float32 as Open3D computes it, so the vertices (the fused point cloud)
  are Open3D's, bit for bit;
* the triangles come from a table built here (:func:`cube_table`) whose faces with four
  sign changes always separate the inside corners, so neighbouring cubes agree and the
  surface has no cracks; Open3D's classic table differs in those ambiguous cubes.

Blocks are processed in the order of their keys and vertices in voxel order, so the
output does not depend on the hash map's order or the thread count.
"""

from __future__ import annotations

import functools

import numba as nb
import numpy as np

#: corner c of a cube sits at offset (c & 1, (c >> 1) & 1, (c >> 2) & 1) in (x, y, z)
_CORNERS = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], np.int64)


def _edges() -> np.ndarray:
    """(12, 3) int64 cube edges as (lower corner, upper corner, axis)."""
    out = []
    for axis in range(3):
        for c in range(8):
            if not (c >> axis) & 1:
                out.append((c, c | (1 << axis), axis))
    return np.array(out, np.int64)


_EDGES = _edges()


def _faces() -> list[list[int]]:
    """The 6 faces of a cube, each as its 4 corners in cyclic order."""
    faces = []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        for side in range(2):
            base = side << axis
            faces.append([base | (du << u) | (dv << v) for du, dv in ((0, 0), (1, 0), (1, 1), (0, 1))])
    return faces


def _cross(u, v):
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


@functools.lru_cache(maxsize=1)
def cube_table() -> tuple[np.ndarray, np.ndarray]:
    """The triangle table of all 256 sign patterns.

    Returns
    -------
    tris : (256, T, 3) int8 edge indices (into the 12 edges of :func:`cube_edges`) of
        each pattern's triangles, padded with -1; pattern bit c set = corner c inside.
        Triangles are wound counter-clockwise seen from outside (positive tsdf).
    counts : (256,) int64 triangles per pattern.

    On each face the sign changes are joined into segments; a face with four (inside
    and outside corners alternating) gets the segments that cut off its inside corners.
    The segments close into loops, one polygon each, fanned into triangles.
    """
    # plain Python (the table is built once per process; numpy per element is slower)
    edges = [tuple(int(x) for x in e) for e in _EDGES]
    index = {(a, b): k for k, (a, b, _) in enumerate(edges)}
    corners = [tuple(int(x) for x in c) for c in _CORNERS]
    mid = [tuple((corners[a][i] + corners[b][i]) / 2.0 for i in range(3)) for a, b, _ in edges]
    rings = [[(index[min(cyc[i], cyc[(i + 1) % 4]), max(cyc[i], cyc[(i + 1) % 4])], cyc[i], cyc[(i + 1) % 4])
              for i in range(4)] for cyc in _faces()]
    per_pattern = []
    for code in range(256):
        inside = [(code >> c) & 1 == 1 for c in range(8)]
        links: dict[int, list[int]] = {}
        for ring in rings:
            cut = [e for e, a, b in ring if inside[a] != inside[b]]
            if len(cut) == 2:
                pairs = [tuple(cut)]
            elif len(cut) == 4:
                # cut off each inside corner: join the two face edges that meet at it
                pairs = []
                for i, (_, c, _) in enumerate(ring):
                    if inside[c]:
                        pairs.append((ring[(i - 1) % 4][0], ring[i][0]))
            else:
                pairs = []
            for a, b in pairs:
                links.setdefault(a, []).append(b)
                links.setdefault(b, []).append(a)
        tris = []
        left = set(links)
        while left:
            start = min(left)
            loop, prev, cur = [start], None, start
            while True:
                nxt = [e for e in links[cur] if e != prev]
                step = nxt[0] if prev is not None else links[cur][0]
                if step == start:
                    break
                loop.append(step)
                prev, cur = cur, step
            left -= set(loop)
            # orientation: the loop's area vector should point from inside to outside
            outward = [0.0, 0.0, 0.0]
            for e in loop:
                a, _, axis = edges[e]
                outward[axis] += 1.0 if inside[a] else -1.0
            fan = [(loop[0], loop[i], loop[i + 1]) for i in range(1, len(loop) - 1)]
            area = [0.0, 0.0, 0.0]
            for i, j, k in fan:
                n = _cross([mid[j][d] - mid[i][d] for d in range(3)], [mid[k][d] - mid[i][d] for d in range(3)])
                area = [area[d] + n[d] for d in range(3)]
            if sum(area[d] * outward[d] for d in range(3)) < 0:
                fan = [(i, k, j) for i, j, k in fan]
            tris.extend(fan)
        per_pattern.append(tris)
    width = max(len(t) for t in per_pattern)
    table = np.full((256, width, 3), -1, np.int8)
    counts = np.zeros(256, np.int64)
    for code, tris in enumerate(per_pattern):
        counts[code] = len(tris)
        if tris:
            table[code, :len(tris)] = tris
    return table, counts


def cube_edges() -> np.ndarray:
    """(12, 4) int64 cube edges as (dx, dy, dz, axis): the edge's lower voxel offset
    from the cube's origin voxel, and its direction."""
    return np.array([[*_CORNERS[a], axis] for a, _, axis in _EDGES], np.int64)


#: the 27 block offsets (dx, dy, dz) in {-1, 0, 1}^3, column (dx + 1) + 3 (dy + 1) + 9 (dz + 1)
_OFFSETS27 = np.array([[dx, dy, dz] for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)], np.int64)


def block_neighbours(keys: np.ndarray) -> np.ndarray:
    """(N, 27) int64: the row of the block at ``key + offset`` for the offsets of
    :data:`_OFFSETS27`, -1 where there is none (column 13 is the block itself).

    Parameters
    ----------
    keys : (N, 3) int block coordinates, no duplicates.
    """
    k = np.asarray(keys, np.int64).reshape(-1, 3)
    if not len(k):
        return np.zeros((0, 27), np.int64)
    lo = k.min(axis=0) - 1
    span = k.max(axis=0) + 2 - lo

    def pack(q):
        q = q - lo
        return (q[:, 0] * span[1] + q[:, 1]) * span[2] + q[:, 2]

    packed = pack(k)
    order = np.argsort(packed)
    sorted_keys = packed[order]
    around = np.full((len(k), 27), -1, np.int64)
    for col, off in enumerate(_OFFSETS27):
        p = pack(k + off)
        at = np.minimum(np.searchsorted(sorted_keys, p), len(k) - 1)
        hit = sorted_keys[at] == p
        around[hit, col] = order[at[hit]]
    return around


@nb.njit(inline="always")
def _at(around, b, x, y, z, r):
    """(block row, x, y, z) of voxel (x, y, z) of block row b where each coordinate may
    reach r (the next block up); block row -1 where that block is absent."""
    c = 13  # the column of offset (0, 0, 0) in _OFFSETS27
    if x >= r:
        x -= r
        c += 1
    if y >= r:
        y -= r
        c += 3
    if z >= r:
        z -= r
        c += 9
    return around[b, c], x, y, z


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _block_codes_masks(b, tsdf, weight, rows, around, thr, ntri, codes, masks, vertex_counts, tri_counts):
    """For block b, in one pass over a copy of its voxels with a one-voxel border:
    codes[b, z, y, x] = the sign pattern of the cube at voxel (x, y, z); masks[b, z, y, x]
    bit a (0-2) = the edge from the voxel along axis a carries a vertex (its ends differ in
    sign and one of the 4 cubes around it is meshed), bit 3 = the cube is meshed (every
    corner present and weighing > thr); the block's vertex and triangle counts."""
    r = codes.shape[1]
    p = r + 2
    # state of voxel (x - 1, y - 1, z - 1) at S[z, y, x]: bit 0 weighs > thr, bit 1 inside
    S = np.zeros((p, p, p), np.uint8)
    for lz in range(p):
        oz = 0 if lz == 0 else (1 if lz <= r else 2)
        z = lz - 1 - (oz - 1) * r
        for ly in range(p):
            oy = 0 if ly == 0 else (1 if ly <= r else 2)
            y = ly - 1 - (oy - 1) * r
            for ox in range(3):
                bb = around[b, ox + 3 * oy + 9 * oz]
                if bb < 0:
                    continue
                row = rows[bb]
                w = weight[row, z, y]
                t = tsdf[row, z, y]
                srow = S[lz, ly]
                if ox == 1:
                    for x in range(r):
                        srow[x + 1] = np.uint8(w[x] > thr) * (np.uint8(1) + np.uint8(2) * np.uint8(t[x] < 0))
                else:
                    x = r - 1 if ox == 0 else 0
                    lx = 0 if ox == 0 else r + 1
                    srow[lx] = np.uint8(w[x] > thr) * (np.uint8(1) + np.uint8(2) * np.uint8(t[x] < 0))
    # cube codes for origins (x - 1, y - 1, z - 1) at C[z, y, x], origins from -1 to r - 1
    q = r + 1
    C = np.empty((q, q, q), np.int16)
    for z in range(q):
        for y in range(q):
            for x in range(q):
                s0 = S[z, y, x]
                s1 = S[z, y, x + 1]
                s2 = S[z, y + 1, x]
                s3 = S[z, y + 1, x + 1]
                s4 = S[z + 1, y, x]
                s5 = S[z + 1, y, x + 1]
                s6 = S[z + 1, y + 1, x]
                s7 = S[z + 1, y + 1, x + 1]
                if s0 & s1 & s2 & s3 & s4 & s5 & s6 & s7 & 1:
                    C[z, y, x] = ((s0 >> 1) | (s1 & 2) | ((s2 & 2) << 1) | ((s3 & 2) << 2)
                                  | ((s4 & 2) << 3) | ((s5 & 2) << 4) | ((s6 & 2) << 5) | ((s7 & 2) << 6))
                else:
                    C[z, y, x] = -1
    nv = 0
    nt = 0
    for z in range(r):
        for y in range(r):
            for x in range(r):
                code = C[z + 1, y + 1, x + 1]
                m = 0
                if code >= 0:
                    nt += ntri[code]
                    m = 8
                codes[b, z, y, x] = max(code, 0)
                s0 = S[z + 1, y + 1, x + 1]
                if s0 & 1:
                    # edge along x: the cubes at origins (x, y - {0,1}, z - {0,1})
                    if (S[z + 1, y + 1, x + 2] ^ s0) & 2 and (
                            C[z + 1, y + 1, x + 1] >= 0 or C[z + 1, y, x + 1] >= 0
                            or C[z, y + 1, x + 1] >= 0 or C[z, y, x + 1] >= 0):
                        m |= 1
                    if (S[z + 1, y + 2, x + 1] ^ s0) & 2 and (
                            C[z + 1, y + 1, x + 1] >= 0 or C[z + 1, y + 1, x] >= 0
                            or C[z, y + 1, x + 1] >= 0 or C[z, y + 1, x] >= 0):
                        m |= 2
                    if (S[z + 2, y + 1, x + 1] ^ s0) & 2 and (
                            C[z + 1, y + 1, x + 1] >= 0 or C[z + 1, y + 1, x] >= 0
                            or C[z + 1, y, x + 1] >= 0 or C[z + 1, y, x] >= 0):
                        m |= 4
                masks[b, z, y, x] = m
                nv += (m & 1) + ((m >> 1) & 1) + ((m >> 2) & 1)
    vertex_counts[b] = nv
    tri_counts[b] = nt


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _block_vertices(b, tsdf, rows, keys, around, masks, offsets, voxel_size, row_start, out):
    """Block b's vertex positions (float32, Open3D's formula) in voxel (z, y, x) and axis
    order from offsets[b]; row_start[b, z, y] = index of the row's first vertex, relative
    to offsets[b]."""
    r = masks.shape[1]
    vs = np.float32(voxel_size)
    k = offsets[b]
    for z in range(r):
        for y in range(r):
            row_start[b, z, y] = k - offsets[b]
            for x in range(r):
                m = masks[b, z, y, x] & 7
                if m == 0:
                    continue
                t0 = tsdf[rows[b], z, y, x]
                gx = np.float32(keys[b, 0] * r + x)
                gy = np.float32(keys[b, 1] * r + y)
                gz = np.float32(keys[b, 2] * r + z)
                for a in range(3):
                    if not (m >> a) & 1:
                        continue
                    bb, xx, yy, zz = _at(around, b, x + (a == 0), y + (a == 1), z + (a == 2), r)
                    t1 = tsdf[rows[bb], zz, yy, xx]
                    ratio = -t0 / (t1 - t0)
                    out[k, 0] = vs * (gx + ratio) if a == 0 else vs * gx
                    out[k, 1] = vs * (gy + ratio) if a == 1 else vs * gy
                    out[k, 2] = vs * (gz + ratio) if a == 2 else vs * gz
                    k += 1


@nb.njit(inline="always")
def _popcount3(m):
    return (m & 1) + ((m >> 1) & 1) + ((m >> 2) & 1)


@nb.njit(cache=True, nogil=True, error_model="numpy")
def _block_triangles(b, codes, masks, around, offsets, row_start, tri_offsets, table, ntri, edges, out):
    """The triangles of block b's meshed cubes into ``out`` from row tri_offsets[b]; a
    vertex is found from its owner voxel's row start and the masks before it."""
    r = codes.shape[1]
    f = tri_offsets[b]
    for z in range(r):
        for y in range(r):
            for x in range(r):
                if not masks[b, z, y, x] & 8:
                    continue
                code = codes[b, z, y, x]
                for t in range(ntri[code]):
                    for j in range(3):
                        e = table[code, t, j]
                        a = edges[e, 3]
                        bb, xx, yy, zz = _at(around, b, x + edges[e, 0], y + edges[e, 1], z + edges[e, 2], r)
                        idx = offsets[bb] + row_start[bb, zz, yy]
                        for xs in range(xx):
                            idx += _popcount3(masks[bb, zz, yy, xs])
                        m = masks[bb, zz, yy, xx]
                        if a >= 1:
                            idx += m & 1
                        if a == 2:
                            idx += (m >> 1) & 1
                        out[f, j] = idx
                    f += 1


@nb.njit(parallel=True, cache=True, nogil=True, error_model="numpy")
def _extract(tsdf, weight, rows, keys, around, thr, voxel_size, table, ntri, edges):
    """All passes in one compiled function (each cached parallel function costs about
    0.1 s to load in a fresh process)."""
    n, r = keys.shape[0], tsdf.shape[1]
    codes = np.empty((n, r, r, r), np.uint8)
    masks = np.empty((n, r, r, r), np.uint8)
    counts = np.empty(n, np.int64)
    tri_counts = np.empty(n, np.int64)
    for b in nb.prange(n):
        _block_codes_masks(b, tsdf, weight, rows, around, thr, ntri, codes, masks, counts, tri_counts)
    offsets = np.zeros(n + 1, np.int64)
    tri_offsets = np.zeros(n + 1, np.int64)
    for b in range(n):
        offsets[b + 1] = offsets[b] + counts[b]
        tri_offsets[b + 1] = tri_offsets[b] + tri_counts[b]
    row_start = np.empty((n, r, r), np.int32)
    vertices = np.empty((offsets[n], 3), np.float32)
    for b in nb.prange(n):
        _block_vertices(b, tsdf, rows, keys, around, masks, offsets, voxel_size, row_start, vertices)
    triangles = np.empty((tri_offsets[n], 3), np.int64)
    for b in nb.prange(n):
        _block_triangles(b, codes, masks, around, offsets, row_start, tri_offsets, table, ntri, edges, triangles)
    return vertices, triangles


def extract_block_mesh(keys: np.ndarray, tsdf: np.ndarray, weight: np.ndarray, voxel_size: float,
                       weight_threshold: float, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes surface of a block grid.

    Parameters
    ----------
    keys : (N, 3) int block coordinates (block (i, j, k) holds voxels ``(i, j, k) * R +
        [0, R)^3``), no duplicates.
    tsdf, weight : (M, R, R, R) float32 indexed ``[row, z, y, x]`` (Open3D's layout), read
        in place.
    voxel_size : voxel edge, scene units.
    weight_threshold : a cube is meshed where all 8 corners weigh strictly more.
    rows : (N,) the row of ``tsdf`` and ``weight`` that holds each block (default
        ``arange(N)``).

    Returns
    -------
    vertices : (V, 3) float32 positions, scene units (voxel (x, y, z) at ``voxel_size *
        (x, y, z)``), in the order of the blocks' keys, then of their voxels (z, y, x),
        then of the edge's axis.
    triangles : (F, 3) int64 vertex indices, counter-clockwise seen from outside
        (positive tsdf).
    """
    keys = np.asarray(keys, np.int64).reshape(-1, 3)
    n = len(keys)
    rows = np.arange(n, dtype=np.int64) if rows is None else np.asarray(rows, np.int64).reshape(-1)
    if len(rows) != n:
        raise ValueError(f"{len(rows)} rows for {n} block keys")
    if n == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int64)
    r = tsdf.shape[1]
    if tsdf.ndim != 4 or tsdf.shape[1:] != (r, r, r) or weight.shape != tsdf.shape:
        raise ValueError(f"tsdf {tsdf.shape} and weight {weight.shape} must both be (M, R, R, R)")
    order = np.lexsort(keys.T[::-1])
    keys, rows = np.ascontiguousarray(keys[order]), np.ascontiguousarray(rows[order])
    around = block_neighbours(keys)
    table, ntri = cube_table()
    vertices, triangles = _extract(tsdf, weight, rows, keys, around, np.float32(weight_threshold),
                                   float(voxel_size), table, ntri, cube_edges())
    return vertices, triangles
