"""The rule-based expert: docks from a centred start; backs off from the rim and retries; its
episodes streamed to the dataset chunk by chunk."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import data, expert, expert_data, rollout
from dockjax.sim import DockingEnv
from tests.data.synthetic import make_traj

STEPS = 1500


@pytest.fixture(scope="module")
def expert_run():
    env = DockingEnv()
    params = expert.make_params(expert.default_config(), env)
    c = env.config
    dock_y = c.a_target[1] - c.docked_offset
    starts = jnp.array([
        [0.0, -1.4, 5.0],  # centred in the start box
        # Tip 3 cm short of the mouth, 10 cm off axis: it meets the funnel rim.
        [0.10, dock_y - c.barrel_depth - 0.03, 5.0],
        [0.12, -1.45, 4.9],
        [-0.1, -1.35, 5.1],
    ])
    keys = jax.random.split(jax.random.PRNGKey(0), len(starts))
    states = jax.vmap(env.reset_to)(keys, starts)
    carry = jax.vmap(expert.init_carry, in_axes=(None, 0))(params, states)
    fn = jax.jit(functools.partial(rollout.rollout, env, expert.policy), static_argnums=(4, 5))
    final, carry, traj = fn(params, carry, states, jax.random.PRNGKey(1), STEPS, True)
    return {"env": env, "final": jax.tree.map(np.asarray, final),
            "carry": jax.tree.map(np.asarray, carry), "traj": jax.tree.map(np.asarray, traj),
            "starts": np.asarray(starts)}


def test_expert_docks_from_centred_start(expert_run):
    env, tr = expert_run["env"], expert_run["traj"]
    c = env.config
    n = int(tr.valid[:, 0].sum())
    assert tr.success[n - 1, 0] == 1 and n < STEPS
    depth, lat, fy = tr.depth[:n, 0], tr.lateral[:n, 0], tr.contact_wrench[:n, 0, 1]
    # Fig. 9: delta rises from outside the mouth to full depth; d_xz ends small.
    assert depth[0] < -0.3 and depth[-1] > c.success_depth
    assert lat[-1] < c.success_lateral
    first_in = int(np.argmax(depth > 0))
    assert np.all(depth[first_in + 20:] > 0), "the tip left the recess after entering"
    # Fig. 8: once inserted, the docking-axis force is pushed toward f_yd = 1 N.
    tail = fy[-100:]
    assert np.all(tail > 0) and abs(np.median(tail) - 1.0) < 0.5
    # No contact before the tip reaches the funnel.
    touch = np.abs(tr.contact_wrench[:n, 0, :3]).sum(-1) > 0
    assert np.all(depth[touch] > -c.guide_length - 0.01)


def test_expert_backs_off_the_rim_and_tries_again(expert_run):
    tr, carry = expert_run["traj"], expert_run["carry"]
    n = int(tr.valid[:, 1].sum())
    assert carry.backoffs[1] >= 1
    touch = np.abs(tr.contact_wrench[:n, 1, :3]).sum(-1) > 0
    rim = touch & (tr.depth[:n, 1] < 0)
    assert rim.any()
    first_rim = int(np.argmax(rim))
    # It retreats: B's tip goes back out by at least 1 cm after the rim contact...
    assert tr.depth[first_rim:, 1].min() < tr.depth[first_rim, 1] - 0.01
    # ...and later gets in deeper than it ever was at the rim.
    assert tr.depth[first_rim:n, 1].max() > 0.05


def test_expert_emits_actions_in_range(expert_run):
    env, tr = expert_run["env"], expert_run["traj"]
    a = tr.action[tr.valid]
    lo, hi = np.asarray(env.action_low), np.asarray(env.action_high)
    assert np.all(a >= lo - 1e-6) and np.all(a <= hi + 1e-6)
    assert np.isfinite(a).all()


def test_expert_data_writes_chunks_in_order_and_drops_the_padding(tmp_path):
    """The last chunk's padding episodes (rolled to keep one compiled shape) never reach the
    file; each chunk's episodes are written under their own seeds, in order."""
    seeds = expert_data.episode_seeds(3, 7)
    rolled = []

    def roll(start):
        rolled.append(start)
        return make_traj(np.random.default_rng(start), [(12, 0, 0), (5, 1, 0), (8, 0, 1)])

    lines = []
    with data.DatasetWriter(tmp_path / "d") as writer:
        expert_data._write_chunks(writer, roll, seeds, [0, 3, 6], 3, 0.0, lines.append)
    assert rolled == [0, 3, 6] and len(lines) == 3 and "7/7 episodes" in lines[-1]
    _, _, info = data.load_transitions(tmp_path / "d")
    np.testing.assert_array_equal(info["seeds"], seeds)
    np.testing.assert_array_equal(info["episode_lengths"], [12, 5, 8] * 2 + [12])


def test_a_second_dataset_of_the_process_reuses_the_rollout_programs(expert_run):
    """The next dataset of one process (the next training seed's) gets the rollout functions
    made for the same env and arguments (equal configs, not the same object), and so their
    compiled programs; other arguments get their own."""
    env = expert_run["env"]
    one = expert_data._rollout_programs(env, 2, expert.default_config(), 1.0)
    assert expert_data._rollout_programs(env, 2, expert.default_config(), 1.0) is one
    assert expert_data._rollout_programs(env, 2, expert.default_config(), 0.0) is not one
    assert expert_data._rollout_programs(env, 1, None, 1.0) is not one
    other = expert.default_config()
    other.approach_speed = float(other.approach_speed) * 2
    assert expert_data._rollout_programs(env, 2, other, 1.0) is not one
