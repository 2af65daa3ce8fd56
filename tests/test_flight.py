"""The flight cascade's action in poses where it has a closed form."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import flight
from dockjax.sim import default_config, host

ENV = default_config()
CFG = flight.default_config()
PARAMS = flight.make_params(CFG, ENV)


def _rot(axis, angle):
    c, s = math.cos(angle), math.sin(angle)
    i, j = [k for k in range(3) if k != axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


@jax.jit
@jax.vmap
def _actions(pos, vel, rot, rates, target, force):
    return flight.action(PARAMS, pos, vel, rot, rates, target, jnp.zeros(3), force)


BATCH = 64  # every call pads to it, so the batch compiles once


def _act(cases):
    """cases: dicts with any of pos, vel, rot, rates, target, force; one jitted batch."""
    rest = dict(pos=np.zeros(3), vel=np.zeros(3), rot=np.eye(3), rates=np.zeros(3),
                target=np.zeros(3), force=np.zeros(3))
    full = [dict(rest, **c) for c in cases] + [rest] * (BATCH - len(cases))
    cols = [jnp.asarray(np.stack([f[k] for f in full]), jnp.float32) for k in rest]
    return np.asarray(_actions(*cols))[: len(cases)]


def test_closed_form_actions():
    g, kp, att = ENV.gravity, np.asarray(CFG.pos_kp), np.asarray(CFG.att_kp)
    x_err = 0.5
    tilt = math.atan2(kp[0] * x_err, g)  # below the cap
    yaw = 0.4
    got = _act([
        {},  # at the target, level and at rest: hover
        {"target": np.array([0, 0, 1.0])},  # climb: a_z = kp_z * 1 m / g
        {"target": np.array([0, 0, -10.0])},  # a deep drop asks for the collective floor only
        {"target": np.array([x_err, 0, 0])},  # tilt toward +x: pitch rate kp_att sin(tilt)
        {"target": np.array([100.0, 0, 0])},  # the tilt is capped
        {"rot": _rot(2, yaw)},  # yawed: turn back at kp_att_z sin(yaw)
        {"rates": np.array([100.0, -100.0, 0])},  # rate damping saturates at omega_max
    ])
    np.testing.assert_allclose(got[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(got[1], [kp[2] / g, 0, 0, 0], atol=1e-5)
    np.testing.assert_allclose(got[2], [CFG.min_collective_g - 1.0, 0, 0, 0], atol=1e-5)
    np.testing.assert_allclose(got[3], [0, 0, att[1] * math.sin(tilt), 0], atol=1e-5)
    cap = math.radians(CFG.max_tilt_deg)
    np.testing.assert_allclose(got[4], [0, 0, att[1] * math.sin(cap), 0], atol=1e-5)
    np.testing.assert_allclose(got[5], [0, 0, 0, -att[2] * math.sin(yaw)], atol=1e-5)
    np.testing.assert_allclose(got[6], [0, -ENV.omega_max, ENV.omega_max, 0], atol=1e-5)


def test_a_push_is_a_position_error_of_equal_acceleration():
    """The feed-forward force enters as force / mass next to the position term."""
    err = np.array([0.05, -0.1, 0.2])
    push = ENV.mass * np.asarray(CFG.pos_kp) * err
    got = _act([{"target": err}, {"force": push}, {"target": err, "force": -push}])
    np.testing.assert_allclose(got[0], got[1], atol=1e-5)
    np.testing.assert_allclose(got[2], 0.0, atol=1e-5)
    assert np.abs(got[0]).max() > 0.1


def test_actions_stay_in_the_env_range():
    rng = np.random.default_rng(0)
    rots = host.quat_to_mat(rng.normal(size=(BATCH, 4)))
    got = _act([{"pos": rng.normal(size=3) * 5, "vel": rng.normal(size=3) * 5, "rot": r,
                 "rates": rng.normal(size=3) * 5} for r in rots])
    assert np.isfinite(got).all()
    assert (got >= np.asarray(PARAMS.action_low) - 1e-6).all()
    assert (got <= np.asarray(PARAMS.action_high) + 1e-6).all()
    assert got[:, 0].max() == pytest.approx(ENV.az_max)  # some demand saturates thrust
