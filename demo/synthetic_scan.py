"""A synthetic optical scan of a CT's subject, with known truth, for the demo and the tests.

The CT skin re-meshed differently (Blender's voxel remesh, then decimation), its face
cut out as a scanner sees it, painted with a texture (a skin tone with coloured marks,
so that colours can be told apart), and written the way a scanner delivers it: in its
own frame (turned and moved), in millimetres, as OBJ with its .mtl and a PNG, or as PLY
with vertex colours. ``scanner_to_ct`` is the true transform back.
"""

import math
import pathlib

import numpy as np

SCANNER_TURN_DEGREES = 8.0  # about the scanner's vertical axis
SCANNER_SHIFT_MM = (35.0, -20.0, 60.0)


def painted_texture(size: int = 512) -> np.ndarray:
    """(size, size, 3) sRGB: a skin tone with smooth variation and coloured marks."""
    y, x = np.mgrid[0:size, 0:size] / size
    base = np.array([0.80, 0.60, 0.50])
    img = base + 0.08 * np.sin(2 * math.pi * 3 * x)[..., None] * np.array([1.0, 0.6, 0.4])
    img += 0.05 * np.cos(2 * math.pi * 5 * y)[..., None] * np.array([0.2, 0.5, 1.0])
    for cx, cy, r, colour in ((0.35, 0.55, 0.05, (0.55, 0.20, 0.20)),
                              (0.65, 0.55, 0.05, (0.20, 0.35, 0.60)),
                              (0.50, 0.35, 0.07, (0.75, 0.30, 0.35)),
                              (0.50, 0.75, 0.06, (0.30, 0.55, 0.30))):
        d = np.hypot(x - cx, y - cy)
        w = np.clip(1.0 - d / r, 0.0, 1.0)[..., None] ** 0.5
        img = img * (1 - w) + np.array(colour) * w
    return np.clip(img, 0.0, 1.0)


def scanner_to_ct() -> np.ndarray:
    """4x4, metres: the scanner's frame (after Blender's import) to the CT's."""
    a = math.radians(SCANNER_TURN_DEGREES)
    m = np.eye(4)
    m[:3, :3] = [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                 [0.0, 0.0, 1.0]]
    m[:3, 3] = np.array(SCANNER_SHIFT_MM) / 1000.0
    return np.linalg.inv(m)


def _cylinder_uv(v: np.ndarray, centre: np.ndarray) -> np.ndarray:
    theta = np.arctan2(v[:, 0] - centre[0], -(v[:, 1] - centre[1]))  # 0 at the face (-Y)
    z = v[:, 2]
    u = 0.5 + theta / (1.2 * math.pi)
    w = (z - z.min()) / max(np.ptp(z), 1e-9)
    return np.stack([u, w], axis=1)


def _midpoint_subdivide(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(e, axis=1)
    unique, inverse = np.unique(key, axis=0, return_inverse=True)
    mid = len(v) + inverse.reshape(3, -1).T  # (F, 3): the midpoints of edges 01, 12, 20
    v = np.concatenate([v, v[unique].mean(axis=1)])
    a, b, c = f.T
    ab, bc, ca = mid.T
    return v, np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c),
                                                     (ab, bc, ca))])


def _compact(v, f):
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def make_scan(ext, skin_vertices: np.ndarray, skin_faces: np.ndarray, folder: pathlib.Path,
              kind: str = "obj", faces: int = 30000, in_ct_frame: bool = False,
              to_scanner: np.ndarray | None = None, upper_only: bool = False,
              eye_holes: float = 0.0) -> pathlib.Path:
    """Write the scan of the CT skin (world vertices, metres, and triangles) into
    ``folder`` as ``scan.obj`` (with .mtl and .png) or ``scan.ply``; returns its path.
    ``in_ct_frame``: leave it where the CT has it (still in millimetres); ``to_scanner``
    (4x4, metres): the CT's frame to the scanner's, instead of ``scanner_to_ct``'s
    inverse. ``upper_only``: only what lies above 20 mm below the nose tip (no mouth, no
    chin); ``eye_holes``: the radius (metres) of a hole where each eye is, seen from the
    front (scanners are blind on the cornea)."""
    surfaces = __import__(f"{ext.__name__}.facetissue_addon.ct.surfaces", fromlist=["x"])
    folder.mkdir(parents=True, exist_ok=True)
    v = np.asarray(skin_vertices, np.float64)
    f = np.asarray(skin_faces, np.int64)
    # What a scanner in front sees: the face and the front of the head down to the neck
    # (from the nose tip, the most anterior point of the head's upper part).
    head = v[v[:, 2] > np.percentile(v[:, 2], 50)]
    tip = head[np.argmin(head[:, 1])]
    p = v[f].mean(axis=1)
    keep = (p[:, 1] < tip[1] + 0.14) & (p[:, 2] > tip[2] - 0.13)
    if upper_only:
        keep &= p[:, 2] > tip[2] - 0.02
    if eye_holes > 0:  # the eyes: 32 mm to each side of the nose, 35 mm above its tip
        front = p[:, 1] < tip[1] + 0.06
        for side in (-1.0, 1.0):
            eye = np.array([tip[0] + side * 0.032, tip[2] + 0.035])
            keep &= ~(front & (np.hypot(*(p[:, [0, 2]] - eye).T) < eye_holes))
    v, f = _compact(v, f[keep])
    # Re-meshed: every triangle split in four, then simplified to another count, so no
    # vertex and no triangle is the CT skin's.
    v, f = surfaces.decimate(*_midpoint_subdivide(v, f), faces)
    v, f = _compact(v, f)
    uv = _cylinder_uv(v, v.mean(axis=0))
    tex = painted_texture()
    # Into the scanner's frame, in millimetres.
    if to_scanner is None:
        to_scanner = np.eye(4) if in_ct_frame else np.linalg.inv(scanner_to_ct())
    vs = (v @ to_scanner[:3, :3].T + to_scanner[:3, 3]) * 1000.0
    if kind == "obj":
        from PIL import Image

        Image.fromarray((tex[::-1] * 255).round().astype(np.uint8)).save(folder / "scan.png")
        (folder / "scan.mtl").write_text("newmtl skin\nKd 1 1 1\nmap_Kd scan.png\n")
        # OBJ is Y up, looking along +Z: Blender's importer turns (x, y, z) to (x, -z, y).
        with open(folder / "scan.obj", "w") as fh:
            fh.write("mtllib scan.mtl\nusemtl skin\n")
            fh.writelines(f"v {x:.4f} {z:.4f} {-y:.4f}\n" for x, y, z in vs)
            fh.writelines(f"vt {a:.6f} {b:.6f}\n" for a, b in uv)
            fh.writelines(f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}\n" for a, b, c in f)
        return folder / "scan.obj"
    # PLY (Z up, as Blender reads it) with vertex colours from the same painting.
    h, w = tex.shape[:2]
    colour = tex[np.clip((uv[:, 1] * h).astype(int), 0, h - 1),
                 np.clip((uv[:, 0] * w).astype(int), 0, w - 1)]
    rgb = (colour * 255).round().astype(np.uint8)
    with open(folder / "scan.ply", "w") as fh:
        fh.write("ply\nformat ascii 1.0\n"
                 f"element vertex {len(vs)}\nproperty float x\nproperty float y\n"
                 "property float z\nproperty uchar red\nproperty uchar green\n"
                 f"property uchar blue\nelement face {len(f)}\n"
                 "property list uchar int vertex_indices\nend_header\n")
        fh.writelines(f"{x:.4f} {y:.4f} {z:.4f} {r} {g} {b}\n"
                      for (x, y, z), (r, g, b) in zip(vs, rgb))
        fh.writelines(f"3 {a} {b} {c}\n" for a, b, c in f)
    return folder / "scan.ply"
