"""The generic face adapted to a target (core): units, the non-rigid fit, reflectance,
the thickness table."""


import numpy as np
import pytest
from conftest import core


def test_units_are_told_from_a_head_sized_mesh():
    un = core.units
    box = np.array([[0, 0, 0], [0.15, 0.18, 0.10]])
    for unit, scale in (("METERS", 1.0), ("CENTIMETERS", 100.0), ("MILLIMETERS", 1000.0)):
        guess = un.guess_units(box * scale)
        assert guess.unit == unit and guess.certain, guess.text()
    # 6.4 units across: no unit makes it a face (6.4 cm is too small, 6.4 m too big); a CT
    # skin 30 cm across makes centimetres the nearest; still not certain.
    odd = un.guess_units(box * 25)
    assert not odd.certain and "no unit gives" in odd.text()
    near = un.guess_units(box * 25, reference=0.3)
    assert near.unit == "CENTIMETERS" and not near.certain
    with pytest.raises(core.errors.FaceTissueError, match="no extent"):
        un.guess_units(np.zeros((4, 3)))
    with pytest.raises(core.errors.FaceTissueError, match="unknown unit"):
        un.unit_scale("FURLONGS")


def test_the_head_size_bounds_count_and_the_diagonal_is_the_boxs():
    un = core.units
    for size in (0.08, 0.8):  # a face scan's diagonal, a head and shoulders': both in
        guess = un.guess_units(np.array([[0.0, 0.0, 0.0], [size, 0.0, 0.0]]))
        assert (guess.unit, guess.certain) == ("METERS", True)
    # a box far from the origin: its diagonal, not its corner's distance
    box = np.array([[10.0, -20.0, 30.0], [10.3, -19.6, 30.0], [10.1, -19.9, 30.0]])
    assert un.diagonal(box) == pytest.approx(0.5, abs=1e-12)
    unsure = un.guess_units(np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]))
    assert not unsure.certain
    assert unsure.text() == ("3 units across: no unit gives a face or head size (8 to 80 cm), "
                             f"took {un.UNIT_NAMES[unsure.unit]}")
