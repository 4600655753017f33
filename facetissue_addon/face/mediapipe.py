"""MediaPipe's canonical face mesh (Apache 2.0, Copyright Google LLC): what Face Tissue
knows of its topology. Its vertex order is MediaPipe Face Mesh's landmark order, so a
face with this topology has every landmark, muscle end and the lips' slit at known
vertices. Left is the patient's left: +x in LPS and in the canonical OBJ.
"""

import numpy as np

VERTICES = 468
# The canonical mesh's neighbours of every vertex named here: a face has MediaPipe's
# topology when it has 468 vertices and each of these has (at least) these neighbours,
# whatever the order or winding of its triangles (a re-triangulated copy keeps them).
NEIGHBOURS = {
    0: (11, 37, 72, 164, 267, 302), 1: (4, 19, 44, 45, 274, 275),
    2: (94, 97, 141, 164, 326, 370), 4: (1, 5, 45, 275), 9: (8, 55, 107, 151, 285, 336),
    10: (108, 109, 151, 337, 338), 13: (12, 14, 38, 82, 87, 268, 312, 317),
    14: (13, 15, 86, 87, 316, 317), 17: (16, 18, 84, 314), 18: (17, 83, 84, 200, 313, 314),
    39: (37, 40, 72, 73, 92, 165, 167), 52: (53, 65, 66, 105, 222, 223, 224),
    61: (57, 76, 146, 185), 63: (46, 53, 68, 70, 104, 105), 66: (52, 65, 69, 105, 107, 108),
    78: (62, 95, 191), 83: (18, 84, 182, 200, 201), 94: (2, 19, 125, 141, 354, 370),
    103: (54, 67, 68, 104), 105: (52, 53, 63, 66, 69, 104), 107: (9, 55, 65, 66, 108, 151),
    109: (10, 67, 69, 108), 123: (50, 116, 117, 137, 147, 187, 227), 150: (135, 136, 149, 169),
    152: (148, 171, 175, 377, 396), 164: (0, 2, 37, 97, 167, 267, 326, 393),
    168: (6, 8, 122, 193, 351, 417), 172: (58, 136, 138, 215),
    175: (152, 171, 199, 208, 396, 428), 193: (8, 55, 122, 168, 189, 221, 245),
    197: (3, 6, 195, 196, 248, 419), 199: (175, 200, 208, 428),
    208: (32, 140, 171, 175, 199, 200, 201), 215: (58, 138, 172, 177, 192, 213),
    227: (34, 116, 123, 127, 137, 234), 230: (23, 24, 119, 120, 229, 231),
    269: (267, 270, 302, 303, 322, 391, 393), 282: (283, 295, 296, 334, 442, 443, 444),
    291: (287, 306, 375, 409), 293: (276, 283, 298, 300, 333, 334),
    296: (282, 295, 299, 334, 336, 337), 308: (292, 324, 415), 313: (18, 200, 314, 406, 421),
    332: (284, 297, 298, 333), 334: (282, 283, 293, 296, 299, 333),
    336: (9, 151, 285, 295, 296, 337), 338: (10, 297, 299, 337),
    352: (280, 345, 346, 366, 376, 411, 447), 379: (364, 365, 378, 394),
    397: (288, 365, 367, 435), 417: (8, 168, 285, 351, 413, 441, 465),
    428: (175, 199, 200, 262, 369, 396, 421), 435: (288, 367, 397, 401, 416, 433),
    447: (264, 345, 352, 356, 366, 454), 450: (253, 254, 348, 349, 449, 451),
}

# Craniofacial landmarks of the T-Table (see landmarks.py), along the midline from the
# forehead down (10, 151, 9, 8, 168, 6, 197, 195, 5, 4, 1, ...): g the most prominent
# point above the nose, n the deepest below it, rhi a third of the way down the dorsum,
# mp half way from subnasale (2) to the upper lip (0), sm the deepest point under the
# lower lip, pg the chin's most prominent, gn below it, me the lowest. Bilateral as
# (patient's right, patient's left): zy the cheek's side at the arch, go the jaw angle,
# mso the brow's lower edge above the eye's centre, mio the lid-cheek junction below it.
THICKNESS_SITES = {
    "g": (9,), "n": (168,), "rhi": (197,), "mp": (164,), "sm": (18,), "pg": (199,),
    "gn": (175,), "me": (152,), "zy": (227, 447), "go": (172, 397), "mso": (52, 282),
    "mio": (230, 450),
}
# Soft-tissue points on the midline: pronasale, subnasale, labrale superius and
# inferius (the lips' outer midpoints), soft pogonion, soft menton.
PRONASALE, SUBNASALE, LABRALE_SUPERIUS, LABRALE_INFERIUS = 4, 2, 0, 17
SOFT_POGONION, SOFT_MENTON = 199, 152

# The muscle template's landmarks as (patient's left, right) vertices, picked on the
# canonical mesh's geometry (millimetres from its centre, x left, z up): zygoma
# (63, 1.5) on the cheekbone below the outer eye corner; mouth corner (24.6, -36.7) the
# cheilion; infraorbital (32.7, 21.5) below the lower lid; upper lip (14.3, -28.2)
# between philtrum and corner; mandible (40.7, -73.2) above the jaw line; masseter
# (65.8, -32.6) at the cheek's side; lower incisors (7.7, -54.2) below the lower lip;
# chin (12.2, -71.6); upper forehead (18.9, 89.1) and (51.3, 81.6) at the face's top
# edge; brow: inner (14, 56.9), middle (39.9, 57.9), outer (49.9, 54.8); nasal root
# (7.7, 38.6).
MUSCLE_LANDMARKS = {
    "zygoma": (352, 123), "mouth_corner": (291, 61), "infraorbital": (450, 230),
    "upper_lip": (269, 39), "mandible": (379, 150), "masseter": (435, 215),
    "lower_incisors": (313, 83), "chin": (428, 208), "forehead_inner": (338, 109),
    "forehead_outer": (332, 103), "brow_inner": (336, 107), "brow_middle": (334, 105),
    "brow_outer": (293, 63), "nasal_root": (417, 193), "brow_corrugator": (296, 66),
}
# The middle of the mouth: between the inner upper (13) and lower (14) lip.
MOUTH_INNER = (13, 14)
# The lips' inner contours, corner to corner; the triangles between them close the slit.
UPPER_LIP_INNER = (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308)
LOWER_LIP_INNER = (78, 95, 88, 178, 87, 14, 317, 402, 318, 324, 308)


def is_mediapipe(n: int, triangles: np.ndarray) -> bool:
    """Whether a face of n vertices has MediaPipe's canonical topology."""
    if n != VERTICES:
        return False
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(t) == 0 or t.min() < 0 or t.max() >= n:
        return False
    pairs = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    have = set(map(tuple, np.concatenate([pairs, pairs[:, ::-1]]).tolist()))
    return all((v, u) in have for v, ring in NEIGHBOURS.items() for u in ring)


def muscle_landmarks() -> dict[str, int | tuple[int, ...]]:
    """The template's landmarks by vertex-group name (zygoma.L, ..., mouth_middle)."""
    out: dict[str, int | tuple[int, ...]] = {"mouth_middle": MOUTH_INNER}
    for name, (left, right) in MUSCLE_LANDMARKS.items():
        out[f"{name}.L"], out[f"{name}.R"] = left, right
    return out


def mouth_slit(triangles: np.ndarray) -> np.ndarray:
    """(F,) bool: the triangles across the closed lips (between the inner contours of the
    upper and the lower lip), an opening for the mass-spring model."""
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    upper = np.isin(t, UPPER_LIP_INNER)
    lower = np.isin(t, LOWER_LIP_INNER)
    only_upper = (upper & ~lower).any(axis=1)
    only_lower = (lower & ~upper).any(axis=1)
    return (upper | lower).all(axis=1) & only_upper & only_lower

def above_slit(outer: np.ndarray) -> np.ndarray:
    """(N,) bool: the face's vertices above the lips' slit (the middle of the lips'
    inner contours, z up) between the mouth's corners: the upper lip and above."""
    outer = np.asarray(outer, np.float64)
    slit = 0.5 * (outer[list(UPPER_LIP_INNER)] + outer[list(LOWER_LIP_INNER)])
    order = np.argsort(slit[:, 0])
    slit_z = np.interp(outer[:, 0], slit[order, 0], slit[order, 2])
    inside = (outer[:, 0] > slit[:, 0].min()) & (outer[:, 0] < slit[:, 0].max())
    return inside & (outer[:, 2] > slit_z)


# The lids facing each other across each eye, (upper, lower): the patient's right eye
# (160 over 144 ... as MediaPipe's FACEMESH_RIGHT_EYE), then the left. The canonical
# mesh closes the eyes with triangles; the pairs keep the lids apart where an eye is
# left open (an opening) too.
EYELID_PAIRS = ((159, 145), (160, 144), (158, 153), (161, 163), (157, 154),
                (386, 374), (387, 373), (385, 380), (388, 390), (384, 381))
