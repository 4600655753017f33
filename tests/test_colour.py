"""colour.py: sRGB <-> linear, CIELAB and Delta E, the viridis thickness map, checked
against scikit-image's colour conversions, matplotlib's viridis, published CIELAB values
of the sRGB primaries and the standards' own thresholds."""

import numpy as np
import pytest
from conftest import core

# CIELAB (D65) of the sRGB primaries and white, as published (Lindbloom's calculator)
PRIMARIES_LAB = {(1.0, 0.0, 0.0): (53.2408, 80.0925, 67.2032),
                 (0.0, 1.0, 0.0): (87.7347, -86.1827, 83.1793),
                 (0.0, 0.0, 1.0): (32.2970, 79.1875, -107.8602),
                 (1.0, 1.0, 1.0): (100.0, 0.0, 0.0),
                 (0.0, 0.0, 0.0): (0.0, 0.0, 0.0)}


def skimage_lab(rgb):
    from skimage.color import rgb2lab

    return rgb2lab(np.asarray(rgb, float)[None])[0]


def skimage_linear(rgb):
    """sRGB -> linear by scikit-image: its XYZ, back through its own matrix."""
    from skimage.color import rgb2xyz

    xyz = rgb2xyz(np.asarray(rgb, float)[None])[0]
    m = rgb2xyz(np.eye(3)[None])[0].T  # columns: the XYZ of each linear primary
    return xyz @ np.linalg.inv(m).T


def test_srgb_to_linear_against_scikit_image_and_the_standard():
    c = core.colour
    x = np.linspace(0.0, 1.0, 41)
    rgb = np.stack([x, x[::-1], np.sqrt(x)], 1)
    np.testing.assert_allclose(c.srgb_to_linear(rgb), skimage_linear(rgb), atol=1e-9)
    # IEC 61966-2-1: linear up to 0.04045 inclusive (the two pieces differ there by 2e-9)
    assert c.srgb_to_linear(0.04045) == 0.04045 / 12.92
    assert c.srgb_to_linear(0.0404501) == pytest.approx(((0.0404501 + 0.055) / 1.055) ** 2.4,
                                                        rel=1e-15)
    assert c.srgb_to_linear(0.5) == pytest.approx(0.21404114048223255, rel=1e-12)
    assert c.srgb_to_linear(0.02) == pytest.approx(0.02 / 12.92, rel=1e-15)
    assert c.srgb_to_linear(1.0) == pytest.approx(1.0, rel=1e-15)


def test_linear_to_srgb_inverts_and_clips():
    c = core.colour
    x = np.linspace(0.0, 1.0, 57)
    np.testing.assert_allclose(c.linear_to_srgb(c.srgb_to_linear(x)), x, atol=1e-12)
    from skimage.color import rgb2xyz, xyz2rgb

    lin = np.stack([x, x ** 3, x[::-1] ** 2], 1)
    m = rgb2xyz(np.eye(3)[None])[0].T
    np.testing.assert_allclose(c.linear_to_srgb(lin), xyz2rgb((lin @ m.T)[None])[0], atol=1e-9)
    # linear up to 0.0031308 inclusive (the two pieces differ there by 3e-8)
    assert c.linear_to_srgb(0.0031308) == 0.0031308 * 12.92
    assert c.linear_to_srgb(0.005) == pytest.approx(1.055 * 0.005 ** (1 / 2.4) - 0.055,
                                                    rel=1e-14)
    assert c.linear_to_srgb(0.214041140482232) == pytest.approx(0.5, abs=1e-12)
    np.testing.assert_allclose(c.linear_to_srgb(np.array([-0.5, 1.5])), [0.0, 1.0], atol=1e-15)


def test_cielab_of_the_primaries_and_of_greys():
    c = core.colour
    rgb = np.array(list(PRIMARIES_LAB))
    np.testing.assert_allclose(c.srgb_to_lab(rgb), np.array(list(PRIMARIES_LAB.values())),
                               atol=2e-3)
    rng = np.random.default_rng(1)
    colours = np.concatenate([rng.uniform(0, 1, (30, 3)), rng.uniform(0, 0.1, (30, 3))])
    np.testing.assert_allclose(c.srgb_to_lab(colours), skimage_lab(colours), atol=2e-2)


def test_cielab_of_dark_colours_is_the_cie_linear_piece():
    c = core.colour
    # below the CIE's epsilon (216/24389) the lightness is kappa Y, kappa = 24389/27; in
    # between (Y 0.0089 to 0.07) it is 116 cbrt(Y) - 16
    for s in (0.0, 0.01, 0.05, 0.09, 0.2, 0.28):
        grey = np.full((1, 3), s)
        y = float(c.srgb_to_linear(s))
        truth = 24389 / 27 * y if y <= 216 / 24389 else 116 * np.cbrt(y) - 16
        lab = c.srgb_to_lab(grey)[0]
        assert lab[0] == pytest.approx(truth, abs=1e-4)
        assert abs(lab[1]) < 1e-3 and abs(lab[2]) < 1e-3
    # a dark chromatic colour: a and b on the linear piece too (scikit-image's formulas)
    dark = np.array([[0.06, 0.01, 0.03], [0.01, 0.07, 0.02], [0.3, 0.02, 0.01]])
    np.testing.assert_allclose(c.srgb_to_lab(dark), skimage_lab(dark), atol=2e-2)


def test_delta_e_by_hand():
    c = core.colour
    a = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.3, 0.3, 0.3]])
    b = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.3, 0.3, 0.3]])
    lab = {k: np.array(v) for k, v in PRIMARIES_LAB.items()}
    truth = [np.linalg.norm(lab[(1.0, 0.0, 0.0)] - lab[(0.0, 1.0, 0.0)]),
             np.linalg.norm(lab[(0.0, 1.0, 0.0)] - lab[(0.0, 0.0, 1.0)]), 0.0]
    np.testing.assert_allclose(c.delta_e(a, b), truth, atol=5e-3)


def test_the_map_is_matplotlibs_viridis():
    import matplotlib

    truth = matplotlib.colormaps["viridis"](np.linspace(0, 1, 11))[:, :3]
    np.testing.assert_allclose(core.colour.VIRIDIS, truth, atol=1e-3)
    # the inverted prisms' red: far from every colour of the map
    red = np.array([core.colour.INVERTED_SRGB])
    np.testing.assert_allclose(red, [[0.9, 0.05, 0.05]], atol=1e-9)
    assert core.colour.delta_e(np.repeat(red, 11, 0), truth).min() > 50


def test_thickness_colours_interpolate_the_map():
    import matplotlib

    c = core.colour
    table = matplotlib.colormaps["viridis"](np.linspace(0, 1, 11))[:, :3]
    top = 0.008
    # the table's own stops, midpoints between them, past either end
    t = np.array([0.0, 0.0008, 0.0016, 0.0072, 0.008, 0.0004, 0.0012, 0.0076, 0.0002,
                  -0.001, 0.02])
    truth = np.concatenate([table[[0, 1, 2, 9, 10]], (table[[0, 1, 9]] + table[[1, 2, 10]]) / 2,
                            [0.75 * table[0] + 0.25 * table[1]], table[[0, 10]]])
    np.testing.assert_allclose(c.thickness_colours(t, top), truth, atol=1.5e-3)
    rgba = c.linear_colours(t, top)
    assert rgba.dtype == np.float32 and rgba.shape == (len(t), 4)
    np.testing.assert_allclose(rgba[:, 3], 1.0)
    np.testing.assert_allclose(rgba[:, :3], skimage_linear(c.thickness_colours(t, top)),
                               atol=1e-6)


def test_colour_scale_max_is_the_next_millimetre_above_the_99th_percentile():
    c = core.colour
    assert c.colour_scale_max(np.array([])) == 0.001
    assert c.colour_scale_max(np.array([0.0042])) == pytest.approx(0.005, abs=1e-15)
    # 0 to 10 mm in 101 steps: the 99th percentile is 9.9 mm, the top 10 mm; a far
    # outlier in the last 1% does not move it
    t = np.arange(101) * 1e-4
    assert c.colour_scale_max(t) == pytest.approx(0.010, abs=1e-15)
    t[-1] = 1.0
    assert c.colour_scale_max(t) == pytest.approx(0.010, abs=1e-15)
    t[-2] = 0.0123  # the percentile itself past 12 mm: 13 mm
    assert c.colour_scale_max(t) == pytest.approx(0.013, abs=1e-15)
    # never below one millimetre
    assert c.colour_scale_max(np.zeros(5)) == pytest.approx(0.001, abs=1e-15)
    assert c.colour_scale_max(np.full(5, 2e-4)) == pytest.approx(0.001, abs=1e-15)
