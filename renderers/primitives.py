"""Simple meshes as (vertices [V, 3], faces [F, 3], uv [V, 2]) tensors, faces counter-clockwise from outside."""
from __future__ import annotations

import math

import torch


def box(size=(1.0, 1.0, 1.0), center=(0.0, 0.0, 0.0)):
    """An axis-aligned box with per-face vertices (sharp normals) and a uv square per face."""
    sx, sy, sz = (0.5 * float(s) for s in size)
    c = torch.tensor(center, dtype=torch.float32)
    # each face: normal axis, sign; corners ordered counter-clockwise seen from outside
    quads = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            a, b = [(axis + 1) % 3, (axis + 2) % 3]
            corners = []
            for (p, q) in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                v = [0.0, 0.0, 0.0]
                v[axis] = sign
                v[a], v[b] = p, q
                corners.append(v)
            if sign < 0:
                corners = corners[::-1]
            quads.append(corners)
    verts = torch.tensor(quads, dtype=torch.float32).reshape(-1, 3) * torch.tensor([sx, sy, sz]) + c
    faces = []
    for i in range(6):
        o = 4 * i
        faces += [[o, o + 1, o + 2], [o, o + 2, o + 3]]
    uv = torch.tensor([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]] * 6)
    return verts, torch.tensor(faces, dtype=torch.int64), uv


def uv_sphere(radius=1.0, center=(0.0, 0.0, 0.0), rings=32, segments=64):
    """A latitude-longitude sphere (z up); uv: u = longitude, v = colatitude (0 at the north pole)."""
    th = torch.linspace(0, math.pi, rings + 1)
    ph = torch.linspace(0, 2 * math.pi, segments + 1)
    T, P = torch.meshgrid(th, ph, indexing="ij")
    verts = torch.stack([torch.sin(T) * torch.cos(P), torch.sin(T) * torch.sin(P), torch.cos(T)], -1)
    verts = verts.reshape(-1, 3) * radius + torch.tensor(center, dtype=torch.float32)
    uv = torch.stack([P / (2 * math.pi), T / math.pi], -1).reshape(-1, 2)
    faces = []
    w = segments + 1
    for i in range(rings):
        for j in range(segments):
            a, b, c, d = i * w + j, i * w + j + 1, (i + 1) * w + j, (i + 1) * w + j + 1
            if i > 0:
                faces.append([a, c, b])
            if i < rings - 1:
                faces.append([b, c, d])
    return verts.float(), torch.tensor(faces, dtype=torch.int64), uv.float()


def cylinder(radius=0.5, height=1.0, center=(0.0, 0.0, 0.0), segments=48):
    """A closed cylinder along z (side + caps, separate vertices for sharp edges)."""
    ph = torch.linspace(0, 2 * math.pi, segments + 1)
    cx, cy, cz = center
    h = 0.5 * height
    x, y = radius * torch.cos(ph) + cx, radius * torch.sin(ph) + cy
    bottom = torch.stack([x, y, torch.full_like(x, cz - h)], -1)
    top = torch.stack([x, y, torch.full_like(x, cz + h)], -1)
    verts = [bottom, top]
    uv = [torch.stack([ph / (2 * math.pi), torch.ones_like(ph)], -1), torch.stack([ph / (2 * math.pi), torch.zeros_like(ph)], -1)]
    faces = []
    n = segments + 1
    for j in range(segments):
        faces += [[j, j + 1, n + j + 1], [j, n + j + 1, n + j]]
    base = 2 * n
    for cap, zc, flip in ((0, cz - h, True), (1, cz + h, False)):
        ring = torch.stack([x, y, torch.full_like(x, zc)], -1)[:-1]
        centre = torch.tensor([[cx, cy, zc]], dtype=torch.float32)
        verts += [ring, centre]
        uv += [0.5 + 0.5 * torch.stack([torch.cos(ph[:-1]), torch.sin(ph[:-1])], -1), torch.tensor([[0.5, 0.5]])]
        ci = base + segments
        for j in range(segments):
            a, b = base + j, base + (j + 1) % segments
            faces.append([ci, b, a] if flip else [ci, a, b])
        base += segments + 1
    return torch.cat(verts).float(), torch.tensor(faces, dtype=torch.int64), torch.cat(uv).float()


def torus(major=0.6, minor=0.2, center=(0.0, 0.0, 0.0), rings=48, segments=24):
    """A torus around the z axis."""
    u = torch.linspace(0, 2 * math.pi, rings + 1)
    v = torch.linspace(0, 2 * math.pi, segments + 1)
    U, Vv = torch.meshgrid(u, v, indexing="ij")
    r = major + minor * torch.cos(Vv)
    verts = torch.stack([r * torch.cos(U), r * torch.sin(U), minor * torch.sin(Vv)], -1).reshape(-1, 3)
    verts = verts + torch.tensor(center, dtype=torch.float32)
    uv = torch.stack([U / (2 * math.pi), Vv / (2 * math.pi)], -1).reshape(-1, 2)
    w = segments + 1
    faces = []
    for i in range(rings):
        for j in range(segments):
            a, b, c, d = i * w + j, i * w + j + 1, (i + 1) * w + j, (i + 1) * w + j + 1
            faces += [[a, c, d], [a, d, b]]
    return verts.float(), torch.tensor(faces, dtype=torch.int64), uv.float()


def grid_plane(size=(4.0, 4.0), center=(0.0, 0.0, 0.0), n=1):
    """A z-up square plane of n x n quads facing +z."""
    xs = torch.linspace(-0.5, 0.5, n + 1)
    Y, X = torch.meshgrid(xs, xs, indexing="ij")
    verts = torch.stack([X * size[0], Y * size[1], torch.zeros_like(X)], -1).reshape(-1, 3)
    verts = verts + torch.tensor(center, dtype=torch.float32)
    uv = torch.stack([X + 0.5, 0.5 - Y], -1).reshape(-1, 2)
    faces = []
    w = n + 1
    for i in range(n):
        for j in range(n):
            a, b, c, d = i * w + j, i * w + j + 1, (i + 1) * w + j, (i + 1) * w + j + 1
            faces += [[a, b, d], [a, d, c]]
    return verts.float(), torch.tensor(faces, dtype=torch.int64), uv.float()


def icosphere(radius=1.0, center=(0.0, 0.0, 0.0), subdivisions=2):
    """A welded sphere (every vertex shared by its faces, no seams) from a subdivided icosahedron; no uv."""
    t = (1.0 + math.sqrt(5.0)) / 2.0
    verts = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t], [0, 1, -t],
             [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]
    faces = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
             [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5], [2, 4, 11],
             [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    for _ in range(subdivisions):
        mid, out = {}, []

        def midpoint(a, b):
            key = (min(a, b), max(a, b))
            if key not in mid:
                mid[key] = len(verts)
                verts.append([(verts[a][k] + verts[b][k]) / 2 for k in range(3)])
            return mid[key]

        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            out += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = out
    v = torch.tensor(verts, dtype=torch.float64)
    v = v / v.norm(dim=-1, keepdim=True) * radius + torch.tensor(center, dtype=torch.float64)
    return v.float(), torch.tensor(faces, dtype=torch.int64)


def weld(vertices: torch.Tensor, faces: torch.Tensor, tol: float = 1e-6):
    """Merge vertices that share a position (UV seams, poles, the box's corners): within `tol` times the size
    of the bounding box, on a grid of that spacing.

    vertices [V, 3], faces [F, 3] -> (index [V] int64: the welded vertex of each input vertex, faces [F, 3]
    indexing the welded vertices). Welded positions are the mean of their copies (`weld_positions`).
    """
    v = vertices.detach().cpu().double()
    extent = float((v.amax(0) - v.amin(0)).max()) if v.numel() else 0.0
    cells = torch.round(v / max(tol * extent, 1e-30)).long()
    _, index = torch.unique(cells, dim=0, return_inverse=True)
    index = index.to(faces.device)
    return index, index[faces]


def weld_positions(vertices: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """[W, 3] mean of the copies of each welded vertex; differentiable (a copy gets its share of the gradient)."""
    n = int(index.max()) + 1 if index.numel() else 0
    total = torch.zeros(n, 3, dtype=vertices.dtype, device=vertices.device).index_add(0, index, vertices)
    count = torch.zeros(n, dtype=vertices.dtype, device=vertices.device).index_add(
        0, index, torch.ones_like(vertices[:, 0]))
    return total / count[:, None]
