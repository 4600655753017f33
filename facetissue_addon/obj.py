"""Wavefront OBJ meshes in, as numpy arrays: positions and triangles (no bpy)."""

import numpy as np

from .errors import FaceTissueError


def read_obj(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Vertex positions (N, 3) and triangles (F, 3); polygons are split as fans."""
    verts, tris = [], []
    try:
        with open(path) as fh:
            for line in fh:
                if line.startswith("v "):
                    verts.append([float(x) for x in line.split()[1:4]])
                elif line.startswith("f "):
                    ids = [int(w.split("/")[0]) for w in line.split()[1:]]
                    ids = [i - 1 if i > 0 else len(verts) + i for i in ids]
                    tris.extend([ids[0], ids[k], ids[k + 1]] for k in range(1, len(ids) - 1))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise FaceTissueError(f"{path}: not a readable OBJ mesh ({e})") from e
    if not verts or not tris:
        raise FaceTissueError(f"{path}: the OBJ file has no triangles")
    return np.array(verts, np.float64), np.array(tris, np.int32)


def y_up_to_lps(verts: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """A model with +Y up and its face toward +Z (the usual export) to LPS (face toward -Y)."""
    return np.stack([verts[:, 0], -verts[:, 2], verts[:, 1]], axis=1) * scale
