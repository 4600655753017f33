"""Small meshes built to trigger one rule each (metres, numpy arrays)."""

import numpy as np


def grid(nx, ny, x0, x1, y0, y1):
    """(x, y, triangles) of a regular grid, triangles counter-clockwise seen from +z."""
    xs, ys = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
    x, y = np.meshgrid(xs, ys, indexing="ij")
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(),
                  idx[:-1, 1:].ravel())
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return x.ravel(), y.ravel(), tris


def wavy_sheet(n=40, seed=0):
    """(verts, faces int32) a wavy open n x n grid: quadrics that differ everywhere, and a
    border to keep (decimation's test mesh)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[:n, :n].astype(np.float64)
    z = np.sin(x / 5.0) * np.cos(y / 7.0) * 3 + rng.normal(0, 0.05, x.shape)
    verts = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    k = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    faces = np.concatenate([np.column_stack([k, k + 1, k + n]),
                            np.column_stack([k + 1, k + n + 1, k + n])]).astype(np.int32)
    return verts, faces


def plane_wall(size=0.2, z=0.0):
    """A square at height z facing +z: the wall below a face."""
    x, y, t = grid(3, 3, -size, size, -size, size)
    return np.stack([x, y, np.full_like(x, z)], 1), t


def box_wall(half=(0.2, 0.2, 0.05), centre=(0.0, 0.0, -0.05)):
    """A closed box, outward normals: a wall with a front and a back."""
    c = np.array(centre)
    h = np.array(half)
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * h + c
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [(q[0], q[1], q[2]) for q in quads] + [(q[0], q[2], q[3]) for q in quads]
    return v, np.array(tris)


def flat_face(n=11, half=0.02, z=0.01):
    """A flat square patch facing +z."""
    x, y, t = grid(n, n, -half, half, -half, half)
    return np.stack([x, y, np.full_like(x, z)], 1), t


def ridge_face(slope=0.3, height=0.03, nx=41, ny=21, half_x=0.04, half_y=0.02):
    """A face folded along a sharp ridge (a nose's bridge): thick tissue under it has
    pillars that cross, so prisms near the crest invert."""
    x, y, t = grid(nx, ny, -half_x, half_x, -half_y, half_y)
    return np.stack([x, y, height - slope * np.abs(x)], 1), t


def gaussian_ridge(kind):
    """The issue's steep ridge: a Gaussian 15 mm high, sigma 2.5 mm, on a 1 mm grid."""
    x, y, tris = grid(81, 81, -0.04, 0.04, -0.04, 0.04)
    r2 = {"ridge": x ** 2, "diagonal": ((x + y) / np.sqrt(2)) ** 2, "bump": x ** 2 + y ** 2}[kind]
    return np.stack([x, y, 0.015 * np.exp(-r2 / (2 * 0.0025 ** 2))], axis=1), tris
