"""Privileged geometry read from the MuJoCo model: collision-geom boxes, poses."""

import numpy as np

_UNIT_CORNERS = np.array(
    [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float
)


def subtree_bodies(model, root_id):
    """All body ids in the subtree of `root_id` (inclusive)."""
    out = [root_id]
    for b in range(root_id + 1, model.nbody):
        p = model.body_parentid[b]
        if p in out:
            out.append(b)
    return out


def collision_geoms(model, body_ids):
    body_ids = set(int(b) for b in body_ids)
    return [
        g
        for g in range(model.ngeom)
        if int(model.geom_bodyid[g]) in body_ids
        and (model.geom_contype[g] != 0 or model.geom_conaffinity[g] != 0)
    ]


def geom_corners(model, data, g):
    """World-frame corners (8x3) of a geom's bounding box (model.geom_aabb)."""
    aabb = model.geom_aabb[g]
    center, half = aabb[:3], aabb[3:]
    local = center + _UNIT_CORNERS * half
    R = data.geom_xmat[g].reshape(3, 3)
    return local @ R.T + data.geom_xpos[g]


def corners_of(model, data, geoms):
    if not geoms:
        return np.zeros((0, 3))
    return np.concatenate([geom_corners(model, data, g) for g in geoms], axis=0)


class Box:
    """An axis-aligned world box (lo, hi) for one collision geom."""

    __slots__ = ("lo", "hi", "owner")

    def __init__(self, pts, owner):
        self.lo = pts.min(axis=0)
        self.hi = pts.max(axis=0)
        self.owner = owner


def planar_frame(points):
    """PCA of xy points: (center_xy, long_axis, short_axis, half_long, half_short)."""
    xy = points[:, :2]
    c = 0.5 * (xy.min(axis=0) + xy.max(axis=0))
    d = xy - xy.mean(axis=0)
    cov = d.T @ d
    w, v = np.linalg.eigh(cov)
    long_ax = v[:, 1]
    short_ax = np.array([-long_ax[1], long_ax[0]])
    pl = xy @ long_ax
    ps = xy @ short_ax
    center = long_ax * 0.5 * (pl.min() + pl.max()) + short_ax * 0.5 * (ps.min() + ps.max())
    return center, long_ax, short_ax, 0.5 * (pl.max() - pl.min()), 0.5 * (ps.max() - ps.min())


def rect_box_distance(center, ax_u, half_u, half_v, box):
    """Approximate xy clearance between an oriented rectangle and an AABB.

    Positive: gap in metres; negative: penetration depth (smallest separating axis).
    """
    ax_v = np.array([-ax_u[1], ax_u[0]])
    bc = 0.5 * (box.lo[:2] + box.hi[:2])
    bh = 0.5 * (box.hi[:2] - box.lo[:2])
    best = -np.inf
    # separating axes: the rectangle's two axes and the world x/y axes
    for axis, rh in ((ax_u, half_u), (ax_v, half_v)):
        proj_b = abs(axis[0]) * bh[0] + abs(axis[1]) * bh[1]
        gap = abs(np.dot(bc - center, axis)) - rh - proj_b
        best = max(best, gap)
    for k in range(2):
        e = np.zeros(2)
        e[k] = 1.0
        proj_r = abs(ax_u[k]) * half_u + abs(ax_v[k]) * half_v
        gap = abs(bc[k] - center[k]) - bh[k] - proj_r
        best = max(best, gap)
    return best


def geom_points(model, data, g):
    """World points of a collision geom: mesh vertices if a mesh, else box corners."""
    if model.geom_type[g] == 7 and model.geom_dataid[g] >= 0:  # mjGEOM_MESH
        mid = model.geom_dataid[g]
        a, n = model.mesh_vertadr[mid], model.mesh_vertnum[mid]
        local = model.mesh_vert[a : a + n]
        R = data.geom_xmat[g].reshape(3, 3)
        return local @ R.T + data.geom_xpos[g]
    return geom_corners(model, data, g)


def points_of(model, data, geoms):
    if not geoms:
        return np.zeros((0, 3))
    return np.concatenate([geom_points(model, data, g) for g in geoms], axis=0)
