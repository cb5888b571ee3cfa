"""The LDCM paper's three training losses, on point maps (PyTorch).

All point maps are (N, 3, H, W) in the camera frame (x right, y down, z forward) in
scene units; ``valid`` (N, 1, H, W) bool marks the ground truth to learn from.

LDCM-small learns the depth and the rays with separate heads: the contract gives the
network no intrinsics, and a ray error would otherwise be charged to the depth. The
three losses below are taken on the point map ``[r_gt * z, z]`` (the predicted depth on
the true rays, as the pipeline back-projects it with K), and :func:`ray_loss` trains
the rays.
"""

from __future__ import annotations

import torch


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def global_loss(points: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Paper eq. (global): mean over valid pixels of ``||P - P_gt||_1 / D_gt``."""
    err = (points - gt).abs().sum(1, keepdim=True) / gt[:, 2:3].clamp_min(1e-6)
    return _masked_mean(err, valid)


def local_loss(points: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, *, anchors: int = 16,
               radius: float = 0.15, samples: int = 4096, generator: torch.Generator = None) -> torch.Tensor:
    """Paper eq. (local), as in MoGe: spheres around sampled anchors of the ground truth.

    Each image gets ``anchors`` anchor pixels and ``samples`` further pixels drawn from its
    valid pixels; sphere j holds the sampled pixels whose true 3D point is within
    ``radius x depth(anchor)`` of the anchor's. Inside a sphere the error ``P - P_gt`` is
    taken after removing its mean over the sphere (a local shift), so the term measures
    the local shape whatever the global offset; each pixel is weighted by ``1 / D_gt`` as
    in the global term, and the spheres count equally.
    """
    n = gt.shape[0]
    flat_valid = valid.reshape(n, -1)
    weights = flat_valid.to(gt.dtype) + 1e-12  # an image without valid pixels draws any, masked below
    idx = torch.multinomial(weights, anchors + samples, replacement=True, generator=generator)  # (N, A + S)
    g = torch.gather(gt.reshape(n, 3, -1), 2, idx.unsqueeze(1).expand(n, 3, -1))
    p = torch.gather(points.reshape(n, 3, -1), 2, idx.unsqueeze(1).expand(n, 3, -1))
    ok = torch.gather(flat_valid, 1, idx)
    centre, g, p, ok = g[:, :, :anchors], g[:, :, anchors:], p[:, :, anchors:], ok[:, anchors:]
    dist = (g.unsqueeze(3) - centre.unsqueeze(2)).norm(dim=1)  # (N, S, A)
    inside = (dist < radius * centre[:, 2].unsqueeze(1)) & ok.unsqueeze(2)
    m = inside.unsqueeze(1).to(gt.dtype)  # (N, 1, S, A)
    diff = (p - g).unsqueeze(3)  # (N, 3, S, 1)
    count = m.sum(2, keepdim=True).clamp_min(1.0)
    shift = (diff * m).sum(2, keepdim=True) / count
    err = ((diff - shift).abs().sum(1, keepdim=True) / g[:, 2:3].unsqueeze(3).clamp_min(1e-6)) * m
    per_sphere = err.sum(2) / count.squeeze(2)  # (N, 1, A)
    has = (inside.sum(1) > 1).unsqueeze(1).to(gt.dtype)
    return (per_sphere * has).sum() / has.sum().clamp_min(1.0)


def normals(points: torch.Tensor) -> torch.Tensor:
    """(N, 3, H-2, W-2) unnormalised normals of the interior pixels, from central
    differences of a (N, 3, H, W) point map."""
    dx = points[:, :, 1:-1, 2:] - points[:, :, 1:-1, :-2]
    dy = points[:, :, 2:, 1:-1] - points[:, :, :-2, 1:-1]
    return torch.cross(dx, dy, dim=1)


def normal_loss(points: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, *,
                max_depth_jump: float = 0.05) -> torch.Tensor:
    """Paper eq. (normal): mean angle (radians) between the normals of P and P_gt, over
    interior pixels whose 4 neighbours are valid and not across a depth edge of the
    ground truth (relative depth jump above ``max_depth_jump``)."""
    n_p = normals(points)
    n_g = normals(gt)
    v = valid.to(gt.dtype)
    ok = (v[:, :, 1:-1, 2:] * v[:, :, 1:-1, :-2] * v[:, :, 2:, 1:-1] * v[:, :, :-2, 1:-1] * v[:, :, 1:-1, 1:-1]) > 0
    z = gt[:, 2:3]
    zc = z[:, :, 1:-1, 1:-1].clamp_min(1e-6)
    jump = torch.maximum((z[:, :, 1:-1, 2:] - z[:, :, 1:-1, :-2]).abs(),
                         (z[:, :, 2:, 1:-1] - z[:, :, :-2, 1:-1]).abs()) / zc
    ok = ok & (jump < max_depth_jump)
    cos = (n_p * n_g).sum(1, keepdim=True) / (n_p.norm(dim=1, keepdim=True) * n_g.norm(dim=1, keepdim=True)
                                               ).clamp_min(1e-12)
    angle = torch.acos(cos.clamp(-1.0 + 1e-6, 1.0 - 1e-6))
    return _masked_mean(angle, ok)


def log_depth_l2(log_depth: torch.Tensor, gt_depth: torch.Tensor, depth_scale: torch.Tensor,
                 valid: torch.Tensor) -> torch.Tensor:
    """Mean squared error of the log depth (an auxiliary term, not the paper's): its
    gradient grows with the error, so the few pixels the coarse depth gets badly wrong
    (depth edges) steer the start of training; the L1 terms alone hold the correction
    at zero there (measured: no change of the validation REL in 500 steps)."""
    target = torch.log(gt_depth.clamp_min(1e-6) / depth_scale.view(-1, 1, 1, 1))
    return _masked_mean((log_depth - target) ** 2, valid)


def ray_loss(rays: torch.Tensor, gt_rays: torch.Tensor) -> torch.Tensor:
    """Mean L1 between predicted and true rays (x/z, y/z), (N, 2, H, W)."""
    return (rays - gt_rays).abs().mean()


def total_loss(log_depth: torch.Tensor, rays: torch.Tensor, gt_depth: torch.Tensor, gt_rays: torch.Tensor,
               valid: torch.Tensor, depth_scale: torch.Tensor, *, w_local: float = 1.0, w_normal: float = 0.1,
               w_ray: float = 0.1, w_log_l2: float = 0.0,
               generator: torch.Generator = None) -> tuple[torch.Tensor, dict]:
    """The weighted sum ``global + w_local local + w_normal normal + w_ray ray + w_log_l2
    log_l2`` and its parts.

    Parameters
    ----------
    log_depth : (N, 1, H, W) predicted log(depth / depth_scale).
    rays : (N, 2, H, W) predicted rays. gt_rays : (N, 2, H, W) from the intrinsics.
    gt_depth : (N, 1, H, W) true depth, scene units (0 = none). valid : (N, 1, H, W) bool.
    depth_scale : (N,) the sparse median the log depth is relative to.
    """
    z = torch.exp(log_depth.clamp(-10.0, 10.0)) * depth_scale.view(-1, 1, 1, 1)
    pred = torch.cat([gt_rays * z, z], 1)
    gt = torch.cat([gt_rays * gt_depth, gt_depth], 1)
    parts = {"global": global_loss(pred, gt, valid),
             "local": local_loss(pred, gt, valid, generator=generator),
             "normal": normal_loss(pred, gt, valid),
             "ray": ray_loss(rays, gt_rays),
             "log_l2": log_depth_l2(log_depth, gt_depth, depth_scale, valid)}
    total = (parts["global"] + w_local * parts["local"] + w_normal * parts["normal"] + w_ray * parts["ray"]
             + w_log_l2 * parts["log_l2"])
    return total, {k: float(v.detach()) for k, v in parts.items()}
