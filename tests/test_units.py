"""The generic face adapted to a target (core): units, the non-rigid fit, reflectance,
the thickness table."""


import numpy as np
import pytest
from conftest import assert_annotations_resolve, core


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


def test_the_units_scales_are_their_definitions():
    un = core.units
    # the inch is 25.4 mm exactly (1959); the metric prefixes
    for unit, metres in (("METERS", 1.0), ("CENTIMETERS", 1e-2), ("MILLIMETERS", 1e-3),
                         ("INCHES", 25.4e-3)):
        assert un.unit_scale(unit) == pytest.approx(metres, rel=1e-15)
        assert un.UnitGuess(unit, True, 1.0).scale == pytest.approx(metres, rel=1e-15)
    assert un.UNIT_NAMES == {"METERS": "m", "CENTIMETERS": "cm", "MILLIMETERS": "mm",
                             "INCHES": "in"}
    # inches are never guessed: 10 units is 10 m, 10 cm or 1 cm, only centimetres fit
    # (10 inches would fit too)
    assert un.guess_units(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])).unit == "CENTIMETERS"
    assert_annotations_resolve(un)


def test_just_outside_the_head_sizes_no_unit_is_certain():
    un = core.units
    for size in (0.079, 0.81, 7.9, 801.0):  # just past the bounds in m, m, cm and mm
        guess = un.guess_units(np.array([[0.0, 0.0, 0.0], [0.0, size, 0.0]]))
        assert not guess.certain, size
    # in centimetres and millimetres the bounds count too: 8 cm and 800 mm
    assert un.guess_units(np.array([[0.0, 0.0, 0.0], [8.0, 0.0, 0.0]])).certain
    assert un.guess_units(np.array([[0.0, 0.0, 0.0], [800.0, 0.0, 0.0]])).unit == "MILLIMETERS"
    with pytest.raises(core.errors.FaceTissueError, match="no vertices"):
        un.diagonal(np.zeros((0, 3)))


def test_the_reference_decides_between_units_nearest_on_a_log_scale():
    un = core.units
    two = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    # 2 units: 2 m, 2 cm or 2 mm, none a head. Without a reference the nearest to the
    # geometric mean of the bounds (sqrt(0.08 * 0.8) = 0.253 m): 2 m (log 2.07, 2 cm: 2.54)
    guess = un.guess_units(two)
    assert (guess.unit, guess.certain, guess.size) == ("METERS", False, 2.0)
    # a skin 5 cm across: 2 cm (log 0.92) beats 2 m (3.69); 4 mm: 2 mm (log 0.69)
    assert un.guess_units(two, reference=0.05).unit == "CENTIMETERS"
    assert un.guess_units(two, reference=0.004).unit == "MILLIMETERS"
    assert un.guess_units(two, reference=1.5).unit == "METERS"
    # no reference, zero or negative: the default
    for ref in (None, 0.0, -0.05):
        assert un.guess_units(two, reference=ref).unit == "METERS"
    # 9 units: 9 m (log 3.57) or 9 cm -- 9 cm fits, certain, whatever the reference
    assert un.guess_units(two * 4.5, reference=5.0).unit == "CENTIMETERS"
    # 0.03 units: 3 cm if metres (log 2.13 from the default), 0.3 mm if centimetres (6.74);
    # a reference of 0.1 mm: centimetres (log 1.10) just before millimetres (1.20)
    small = two * 0.015
    assert un.guess_units(small).unit == "METERS"
    assert un.guess_units(small, reference=1e-4).unit == "CENTIMETERS"
    assert un.guess_units(small, reference=1e-6).unit == "MILLIMETERS"
