"""Session fixtures: one env, one compile of each scripted flight, shared by all sim tests.

DOCKJAX_TEST_ENV="substeps=1,barrel_staves=6" runs the physics tests against a variant of the
env config, to check whether a cheaper setting still passes them.
"""

import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from dockjax.sim import DockingEnv, parse_overrides

from .scenarios import closed_loop, open_loop

OPEN_STEPS = 200
CLOSED_STEPS = 500


@pytest.fixture(scope="session")
def env():
    over = parse_overrides(os.environ.get("DOCKJAX_TEST_ENV", ""))
    return DockingEnv(ml_collections.ConfigDict(over) if over else None)


# A cheaper world for tests of the env's contract, not of its physics: fewer staves, one
# substep and one solver iteration compile in a fraction of the default world's time.
CONTRACT_ENV = {"barrel_staves": 3, "substeps": 1, "solver_iterations": 1,
                "solver_ls_iterations": 1}


@pytest.fixture(scope="session")
def contract_env():
    return DockingEnv(ml_collections.ConfigDict(CONTRACT_ENV))


@pytest.fixture(scope="session")
def open_run(env):
    """Constant-action flights, one env each (the rows of `cases`), 1 s long."""
    c = env.config
    hover = jnp.zeros(8)
    cases = {
        "hover": (hover, None),
        "free_fall": (jnp.array([-1.0, 0, 0, 0, -1.0, 0, 0, 0]), "motors_off"),
        "rate_x": (hover.at[5].set(1.0), None),
        "rate_y": (hover.at[6].set(-1.0), None),
        "rate_z": (hover.at[7].set(0.5), None),
        "truncate": (hover, "near_limit"),
        "nan_action": (hover.at[2].set(jnp.nan), None),
        "mixed": (jnp.array([0.02, 0.3, -0.2, 0.5, -0.01, -0.4, 0.25, -0.6]), None),
        "blown_up": (hover, "wild_qvel"),
    }
    names = list(cases)
    b_start = jnp.array([0.0, -1.4, 5.0])
    keys = jax.random.split(jax.random.PRNGKey(0), len(names))
    states = jax.vmap(env.reset_to, in_axes=(0, None))(keys, b_start)
    ps = states.pipeline_state
    off = jnp.array([cases[n][1] == "motors_off" for n in names])
    near = jnp.array([cases[n][1] == "near_limit" for n in names])
    wild = jnp.array([cases[n][1] == "wild_qvel" for n in names])[:, None]
    qvel = jnp.where(wild, ps.data.qvel.at[:, 0].set(3e38).at[:, 4].set(-3e38), ps.data.qvel)
    ps = ps.replace(
        data=ps.data.replace(qvel=qvel),
        ctrl=ps.ctrl.replace(thrust=jnp.where(off[:, None, None], 0.0, ps.ctrl.thrust)),
        step=jnp.where(near, c.max_steps - 10, ps.step),
    )
    states = states.replace(pipeline_state=ps)
    actions = jnp.stack([cases[n][0] for n in names])
    trace = open_loop(env, OPEN_STEPS)(states, actions)
    trace = {k: np.asarray(v) for k, v in trace.items()}
    return {"names": names, "initial": jax.tree.map(np.asarray, states), "trace": trace,
            "actions": np.asarray(actions)}


def closed_scenarios(env, names=None):
    """`closed_run`'s table by name: B's start, the end of its moving goal, the goal's speed
    (m/s) and the feed-forward push on B (N), stacked in the order of `names` (default all)."""
    dock = jnp.asarray(env.config.a_target) - jnp.array([0.0, env.config.docked_offset, 0.0])
    # Docked delta is barrel_depth; start B so that delta = -0.03 (outside the mouth).
    back = env.config.barrel_depth + 0.03
    scen = {
        "dock": (dock + jnp.array([0.01, -back, 0.01]), dock + jnp.array([0, 0.01, 0]), 0.05, 1.0),
        "rim": (dock + jnp.array([0.072, -back - 0.02, 0]), dock + jnp.array([0.072, 0, 0]), 0.05, 1.0),
        "push1": (dock - jnp.array([0, 0.002, 0]), dock, 0.05, 1.0),
        "push5": (dock - jnp.array([0, 0.002, 0]), dock, 0.05, 5.0),
    }
    names = list(scen) if names is None else list(names)
    return {"names": names,
            "starts": jnp.stack([scen[n][0] for n in names]),
            "ends": jnp.stack([scen[n][1] for n in names]),
            "speeds": jnp.array([scen[n][2] for n in names]),
            "push": jnp.array([[0.0, scen[n][3], 0.0] for n in names])}


@pytest.fixture(scope="session")
def closed_run(env):
    """Flights under the position/attitude cascade, B's goal moving toward A."""
    a = jnp.asarray(env.config.a_target)
    sc = closed_scenarios(env)
    names, starts, ends, speeds, push = (sc[k] for k in ("names", "starts", "ends", "speeds", "push"))
    keys = jax.random.split(jax.random.PRNGKey(1), len(names))
    states = jax.vmap(env.reset_to)(keys, starts)
    trace = closed_loop(env, CLOSED_STEPS)(states, jnp.tile(a, (len(names), 1)), ends, speeds, push)
    return {"names": names, "trace": {k: np.asarray(v) for k, v in trace.items()}}


def row(run, name):
    i = run["names"].index(name)
    return {k: v[i] for k, v in run["trace"].items()}
