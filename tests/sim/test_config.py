"""The env config's parts and its validation, without building an env."""

import math

import ml_collections
import pytest

from dockjax.sim import config, default_config, validate


def test_each_part_sets_its_own_fields():
    """The parts together give the whole config, and no part sets a field another sets."""
    seen = {}
    for section in config.SECTIONS:
        c = ml_collections.ConfigDict()
        section(c)
        for name in c:
            assert name not in seen, f"{name} set by {seen.get(name)} and {section.__name__}"
            seen[name] = section.__name__
    assert set(seen) == set(default_config())


def test_the_default_config_is_valid_and_consistent():
    c = default_config()
    validate(c)
    # The docked pose puts the tip end at the bottom of the barrel.
    assert c.tip_end[1] - c.docked_offset - c.barrel_mouth[1] == pytest.approx(c.barrel_depth)
    assert c.success_depth <= c.barrel_depth and c.tip_radius < c.barrel_radius
    # The physics step resolves the contact time constant (MuJoCo needs >= 2 steps).
    assert c.contact_solref[0] >= 2 * c.ctrl_dt / c.substeps


def test_every_listed_range_is_enforced():
    for names, bad in ((config.POSITIVE, 0.0), (config.NONNEGATIVE, -1e-3),
                       (config.COUNTS, 0), (config.POSITIVE, math.nan)):
        for name in names:
            c = default_config()
            c[name] = bad
            with pytest.raises(ValueError, match=rf"config\.{name}"):
                validate(c)


@pytest.mark.parametrize("field,value,needle", [
    ("barrel_staves", 2, "barrel_staves"),
    ("funnel_angle_deg", 90.0, "funnel_angle_deg"),
    ("stave_radius", 0.05, "stave_radius"),
    ("tip_length", 0.05, "tip_length"),
    ("success_depth", 0.2, "success_depth"),
    ("az_min", -1.5, "az_min"),
    ("az_max", -1.0, "az_min/az_max"),
    ("guide_r_min", 3.0, "guide_r_min"),
    ("fail_penalty", 1.0, "fail_penalty"),
    ("success_bonus", -1.0, "success_bonus"),
    ("force_error_cap", 0.0, "force_error_cap"),
    ("fail_tilt_deg", 10.0, "fail_tilt_deg"),
    ("frame_solref", (0.004, 1.0), "frame_solref"),
    ("contact_solimp", (0.99, 0.95, 0.001, 0.5, 2.0), "contact_solimp"),
    ("bounds_z", (8.0, 0.2), "bounds_z"),
    ("task", "hover", "task"),
    ("max_steps", 100, "max_steps"),
    ("tip_end", (0.0, 0.39), "tip_end"),
])
def test_relations_between_fields_are_enforced(field, value, needle):
    c = default_config()
    c[field] = value
    with pytest.raises(ValueError, match=needle):
        validate(c)


def test_an_uncapped_force_error_is_valid():
    c = default_config()
    c.force_error_cap = None
    validate(c)


def test_max_target_distance_is_the_far_corner_plus_the_margin():
    c = default_config()
    c.a_target, c.docked_offset, c.bounds_xy, c.bounds_z = (0.0, 0.0, 1.0), 0.5, 1.0, (0.0, 2.0)
    # B's target (0, -0.5, 1) is farthest from the corners at y = +1: sqrt(1 + 1.5^2 + 1).
    assert config.max_target_distance(c, margin=0.25) == pytest.approx(math.sqrt(4.25) + 0.25)
