import math

import jax.numpy as jnp
import numpy as np

from dockjax.sim import default_config, reward

from .conftest import row


def _params():
    return reward.make_params(default_config())


def test_terms_against_hand_computation():
    p = _params()
    t = reward.terms(p, jnp.float32(0.1), jnp.float32(0.2), jnp.array([3.0, 4.0, 0.0]),
                     jnp.array([0.0, 0.0, 1.0]), jnp.float32(0.05), jnp.float32(0.01),
                     jnp.float32(2.5), jnp.bool_(True))
    assert math.isclose(float(t["r_rot"]), -0.3, rel_tol=1e-6)
    assert math.isclose(float(t["r_pos"]), -6.0, rel_tol=1e-6)
    # In the guide: r_min + (r_max - r_min) (delta + d_g) / (d_b + d_g) = 2 * 0.07 / 0.16.
    assert math.isclose(float(t["r_guide"]), 2 * 0.07 / 0.16, rel_tol=1e-5)
    assert math.isclose(float(t["r_force"]), -1.5, rel_tol=1e-6)
    total = reward.total(p, t, jnp.bool_(False))
    hand = (0.1 * -0.3 + 1.02 * -6.0 + 1.0 * 2 * 0.07 / 0.16 + 0.3 * -1.5) * 0.005
    assert math.isclose(float(total), hand, rel_tol=1e-5)
    failed = reward.total(p, t, jnp.bool_(True))
    assert math.isclose(float(failed), hand + p.fail_penalty, rel_tol=1e-5)
    docked = reward.total(p, t, jnp.bool_(False), jnp.bool_(True))
    assert math.isclose(float(docked), hand + p.success_bonus, rel_tol=1e-5)


def test_force_error_is_capped_and_uncapped_on_request():
    def r_force(cap):
        c = default_config()
        c.force_error_cap = cap
        p = reward.make_params(c)
        return float(reward.terms(p, 0.0, 0.0, jnp.zeros(3), jnp.zeros(3), jnp.float32(0.1),
                                  jnp.float32(0.0), jnp.float32(1183.0), jnp.bool_(True))["r_force"])

    assert r_force(10.0) == -10.0
    assert r_force(None) == -1182.0  # eq. (15) as written


def test_return_bounds_hold_every_return_and_are_reached():
    p = _params()
    d = 3.0
    lo_r, hi_r = reward.step_bounds(p, d)
    lo, hi = reward.return_bounds(p, d, 0.99)
    rng = np.random.default_rng(0)
    g = 0.99 ** np.arange(2000)
    for _ in range(200):
        n = int(rng.integers(1, 2000))
        r = rng.uniform(lo_r, hi_r, n)
        end = rng.choice([0.0, p.fail_penalty, p.success_bonus])
        ret = float(np.sum(g[:n] * r) + g[n - 1] * end)
        assert lo <= ret <= hi
    # Extremes: docked at the best step forever, or failing at once at the worst one.
    assert math.isclose(hi, max(hi_r / 0.01, hi_r + p.success_bonus), rel_tol=1e-9)
    assert math.isclose(lo, min(lo_r / 0.01, lo_r + p.fail_penalty), rel_tol=1e-9)


def test_guide_area_edges():
    p = _params()
    g = lambda depth, lat: float(reward.terms(p, 0.0, 0.0, jnp.zeros(3), jnp.zeros(3),
                                              jnp.float32(depth), jnp.float32(lat), 0.0,
                                              False)["r_guide"])
    assert g(-0.021, 0.0) == 0.0  # before the funnel
    assert g(-0.02, 0.0) == 0.0  # funnel entrance pays r_min = 0
    assert g(0.05, 0.041) == 0.0  # off the axis by more than the barrel radius
    assert math.isclose(g(0.14, 0.0), 2.0, rel_tol=1e-6)
    assert math.isclose(g(0.30, 0.0), 2.0, rel_tol=1e-6)  # clipped at r_max
    assert g(0.0, 0.0) > g(-0.01, 0.0)


def test_rotation_term_matches_rotation_angle(open_run, env):
    """The env's r_rot equals -(theta_A + theta_B) from each quaternion's angle."""
    tr = row(open_run, "mixed")
    q = tr["qpos"][-1]
    angle = lambda quat: 2 * np.arccos(np.clip(abs(quat[0]) / np.linalg.norm(quat), 0, 1))
    expected = -(angle(q[3:7]) + angle(q[10:14]))
    obs = tr["obs"][-1]
    a_err, b_err = obs[0:3], obs[24:27]
    r_pos = -(np.linalg.norm(a_err) + np.linalg.norm(b_err))
    c = env.config
    assert expected < -0.05
    shaped = (c.alpha_rot * expected + c.alpha_pos * r_pos) * c.ctrl_dt
    assert math.isclose(float(tr["reward"][-1]), shaped, rel_tol=1e-3, abs_tol=1e-6)
