"""Contact physics: insertion, rim contact, penetration, wrench steadiness, success hold."""

import numpy as np

from dockjax.sim.env import FAIL_NONE

from .conftest import row


def _until_done(tr):
    done = tr["done"]
    return int(np.argmax(done)) + 1 if done.any() else len(done)


def test_tip_pushed_into_recess(closed_run, env):
    """Inside the barrel: delta > 0, A feels the push along +y, the guide reward is paid."""
    tr = row(closed_run, "dock")
    n = _until_done(tr)
    contact = np.abs(tr["wrench"][:n, 1]) > 0
    assert tr["depth"][0] < 0 < tr["depth"][n - 1]
    assert contact.any()
    assert np.all(tr["depth"][:n][contact] > 0)
    fy = tr["wrench"][:n, 1][contact]
    assert np.median(fy) > 0 and fy.mean() > 0.1
    inside = tr["depth"][:n] > 0
    assert np.all(tr["r_guide"][:n][inside] > 0)
    assert tr["r_guide"][n - 1] > 0.9 * env.config.guide_r_max
    touching = np.abs(tr["wrench"][:n, :3]).sum(1) > 0
    paid = tr["r_force"][:n] != 0
    assert paid.any() and not np.any(paid & ~touching & (tr["penetration"][:n] == 0))
    cap = env.config.force_error_cap
    error = np.abs(tr["wrench"][:n, 1][paid] - env.config.force_target)
    np.testing.assert_allclose(tr["r_force"][:n][paid],
                               -np.minimum(error, np.inf if cap is None else cap), rtol=1e-5)


def test_tip_on_rim_touches_outside(closed_run, env):
    tr = row(closed_run, "rim")
    n = _until_done(tr)
    contact = np.abs(tr["wrench"][:n]).sum(1) > 0
    assert np.any(contact & (tr["depth"][:n] < 0)), "the tip never touched the rim"
    lat = tr["lateral"][:n][contact & (tr["depth"][:n] < 0)]
    assert lat.min() > env.config.barrel_radius - env.config.tip_radius
    assert tr["success"][:n].sum() == 0


def test_penetration_under_docking_force(closed_run):
    for name in ("dock", "push1", "push5"):
        tr = row(closed_run, name)
        assert tr["penetration"].max() < 2e-3, name


def test_wrench_is_steady_under_constant_push(closed_run, env):
    """Pushed with the docking force f_yd and held, the contact does not chatter open and the
    force along the docking axis stays within a narrow band; off-axis force stays small.

    Held at 1 N the tip rests about 0.1 um deep, so a rounding-sized difference between
    compiles can read the contact open for a single step: in these 100 steps none at XLA:CPU's
    -O1, three lone steps at the suite's -O0 (AMD EPYC). Chatter is the contact opening for
    consecutive steps, or so often that it no longer carries the push, and that is what fails
    here: open steps stay lone, and the held force averages at least 90 % of the closed
    contact's."""
    tr = row(closed_run, "push1")
    tail = slice(100, 200)  # after the first contact transient, before the success ends it
    fy = tr["wrench"][tail, 1]
    is_open = fy <= 0
    assert not np.any(is_open[1:] & is_open[:-1]), "contact stayed open during a constant push"
    closed = fy[~is_open]
    assert fy.mean() >= 0.9 * closed.mean(), f"contact opened in {is_open.sum()} of {len(fy)} held steps"
    assert closed.std() < 0.3 * closed.mean()
    assert np.abs(tr["wrench"][tail, [0, 2]]).max() < 0.5 * env.config.force_target + closed.mean()


def test_success_hold_counter(closed_run, env):
    """Success is declared at exactly the step the hold reaches success_hold_steps; the hold
    resets whenever the tip leaves the region."""
    c = env.config
    tr = row(closed_run, "dock")
    n = _until_done(tr)
    assert tr["success"][n - 1] == 1 and tr["failure"][n - 1] == FAIL_NONE
    assert tr["truncation"][n - 1] == 0
    assert tr["hold"][n - 1] == c.success_hold_steps
    in_region = (tr["depth"] >= c.success_depth) & (tr["lateral"] <= c.success_lateral)
    first = int(np.argmax(in_region[:n]))
    assert np.all(in_region[first:n])
    assert n - first == c.success_hold_steps
    assert tr["success"][: n - 1].sum() == 0
    np.testing.assert_array_equal(tr["hold"][:first], 0)
