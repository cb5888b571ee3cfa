"""Small rendered scenes with known depth for the multi-view tests: planes seen by a few
cameras looking down +z, rendered with the demo's ray caster (texture fixed to the
world, so every view agrees photometrically)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sfm_densify.demo.scenes import Renderer, SceneMesh, look_at


@dataclass
class RenderedView:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 z-depth, 0 = miss
    K: np.ndarray
    cam_from_world: np.ndarray


def quad(x0, x1, y0, y1, z, strength=1.0, color=(0.8, 0.6, 0.5)):
    """A rectangle on the plane z = const (world frame)."""
    V = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float)
    return V, np.array([[0, 1, 2], [0, 2, 3]]), np.tile(color, (4, 1)), np.full(4, strength)


def scene(*quads) -> SceneMesh:
    V, F, C, S, off = [], [], [], [], 0
    for v, f, c, s in quads:
        V.append(v)
        F.append(f + off)
        C.append(c)
        S.append(s)
        off += len(v)
    F = np.concatenate(F)
    return SceneMesh(np.concatenate(V), F, np.concatenate(C), np.concatenate(S), np.zeros(len(F), np.int8),
                     ("all",))


def render_views(mesh: SceneMesh, centers, width=320, height=240, focal=300.0, target_z=5.0):
    """One view per camera centre, each looking down +z (identity rotation)."""
    r = Renderer(mesh)
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
    out = []
    for c in centers:
        c = np.asarray(c, float)
        P = look_at(c, [c[0], c[1], target_z], up=(0.0, -1.0, 0.0))
        rgb, depth = r.render(K, P, width, height, supersample=2)
        out.append(RenderedView(rgb, depth, K, P))
    return out
