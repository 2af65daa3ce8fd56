import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from dockjax import normalization, policy
from dockjax.agents import bc, critics, offline_train, td3bc
from dockjax.data import transitions as table
from dockjax.training.config import freeze


def _small_td3bc(**overrides):
    c = td3bc.default_config()
    c.hidden_sizes = (32, 32)
    c.batch_size = 256
    c.actor_lr = 1e-3
    c.critic_lr = 1e-3
    c.update(overrides)
    return c


def test_default_config_matches_table2():
    c = td3bc.default_config()
    assert (c.batch_size, c.tau, c.policy_noise, c.noise_clip, c.policy_delay) == (
        4096, 0.005, 0.2, 0.5, 2)
    assert (c.actor_lr, c.critic_lr, c.alpha, c.gamma) == (3e-4, 3e-4, 2.5, 0.99)
    assert c.target_pessimism == 1.0  # TD3's minimum of the twins
    assert tuple(c.hidden_sizes) == (512, 256)


def test_twin_target_blends_the_minimum_and_the_mean():
    q = jnp.array([[1.0, -4.0, 2.5], [3.0, 0.0, 2.5]])
    np.testing.assert_array_equal(td3bc.twin_target(q, 1.0), jnp.min(q, axis=0))
    np.testing.assert_allclose(td3bc.twin_target(q, 0.0), [2.0, -2.0, 2.5])
    np.testing.assert_allclose(td3bc.twin_target(q, 0.5), [1.5, -3.0, 2.5])


def _fit_and_eval(module, config, data, num_updates):
    nz = normalization.from_data(data.observations, data.actions)
    tr = table.normalize(data.transitions(), nz)
    low, high = offline_train.action_range(tr.actions)
    state = module.init(config, jax.random.PRNGKey(0), data.obs_dim, data.act_dim, nz, low, high)
    state, metrics = offline_train.train_chunk(module.update, config, state, tr, num_updates)
    pred = policy.act(state.actor_params, nz, data.held_out)
    err = np.mean((np.asarray(pred) - data.policy(data.held_out)) ** 2)
    return err / np.var(data.actions), metrics


def test_td3bc_with_zero_alpha_is_behaviour_cloning(linear_data):
    rel_err, metrics = _fit_and_eval(td3bc, _small_td3bc(alpha=0.0), linear_data, 1000)
    assert float(metrics["lambda"]) == 0.0
    # (With the default alpha = 2.5 the same run is off by more than 100% of the variance.)
    assert rel_err < 0.02, rel_err


def test_bc_recovers_linear_policy(linear_data):
    c = bc.default_config()
    c.hidden_sizes, c.batch_size, c.lr = (32, 32), 256, 1e-3
    rel_err, _ = _fit_and_eval(bc, c, linear_data, 400)
    assert rel_err < 0.01, rel_err


# --- a three-state MDP with a closed-form, action-independent Q --------------------------------
# A --r=1--> B (bootstrap); B --r=2--> terminal (terminated=1; next_obs points back at A so that a
# wrong bootstrap would be visible); C --r=0--> B, a time-out (truncated=1, terminated=0): must
# still bootstrap. Q(B)=2, Q(A)=1+g*2, Q(C)=g*2.
GAMMA = 0.9
STATES = {"A": [1.0, 0.0], "B": [0.0, 1.0], "C": [-1.0, -1.0]}
Q_TRUE = {"A": 1 + GAMMA * 2, "B": 2.0, "C": GAMMA * 2}


def _mdp_transitions(n_per_state=200, seed=0):
    rng = np.random.default_rng(seed)
    rows = [("A", 1.0, "B", 0.0, 0.0), ("B", 2.0, "A", 1.0, 0.0), ("C", 0.0, "B", 0.0, 1.0)]
    obs, nxt, rew, term, trunc = [], [], [], [], []
    for s, r, s2, te, tr in rows:
        obs += [STATES[s]] * n_per_state
        nxt += [STATES[s2]] * n_per_state
        rew += [r] * n_per_state
        term += [te] * n_per_state
        trunc += [tr] * n_per_state
    actions = rng.uniform(-1, 1, size=(len(obs), 1))
    return table.make(obs, actions, rew, nxt, term, trunc)


def _mdp_td3bc(**overrides):
    # The MDP's table has one observation, and rewards of the size of the Q they imply.
    c = _small_td3bc(**overrides)
    c.critic.observation, c.critic.reward_scale = "noisy", 1.0
    return c


def test_terminated_transitions_do_not_bootstrap():
    tr = _mdp_transitions(n_per_state=4)
    c = _mdp_td3bc(gamma=GAMMA)
    state = td3bc.init(c, jax.random.PRNGKey(0), 2, 1, None, -1.0, 1.0)
    y = jax.jit(td3bc.critic_targets, static_argnums=0)(
        ml_collections.FrozenConfigDict(c), state, tr, jax.random.PRNGKey(1))
    term = np.asarray(tr.terminated) == 1.0
    np.testing.assert_array_equal(np.asarray(y)[term], np.asarray(tr.rewards)[term])
    # ...while the others (including the truncated ones) do bootstrap on the random critic.
    assert np.all(np.asarray(y)[~term] != np.asarray(tr.rewards)[~term])


def test_td3bc_critic_learns_closed_form_q():
    c = _mdp_td3bc(gamma=GAMMA, tau=0.05, critic_lr=3e-3, batch_size=128)
    tr = offline_train.fit_to_learner(c, _mdp_transitions())
    state = td3bc.init(c, jax.random.PRNGKey(0), 2, 1, None, -1.0, 1.0)
    state, metrics = offline_train.train_chunk(td3bc.update, c, state, tr, 600)
    assert int(state.step) == 600
    acts = jnp.linspace(-1, 1, 11)[:, None]
    for name, s in STATES.items():
        obs = jnp.tile(jnp.asarray(s)[None], (11, 1))
        q = critics.twin_critics(c).apply({"params": state.critic_params}, obs, acts)
        np.testing.assert_allclose(q, Q_TRUE[name], atol=0.15, err_msg=name)
    assert np.isfinite(float(metrics["critic_loss"]))


def test_target_actions_stay_in_dataset_range():
    c = _small_td3bc(policy_noise=100.0, noise_clip=1e3)
    lo, hi = [-1.0, -0.5, 0.0], [1.0, 2.0, 0.5]
    state = td3bc.init(c, jax.random.PRNGKey(0), 6, 3, None, lo, hi)
    next_obs = jax.random.normal(jax.random.PRNGKey(1), (2000, 6))
    target_actions = jax.jit(td3bc.target_actions, static_argnums=0)
    a = np.asarray(target_actions(
        ml_collections.FrozenConfigDict(c), state.actor_target_params, next_obs,
        state.action_low, state.action_high, jax.random.PRNGKey(2)))
    low, high = np.array(lo), np.array(hi)
    assert np.all(a >= low) and np.all(a <= high)
    for d in range(3):
        assert np.any(a[:, d] == low[d]) and np.any(a[:, d] == high[d])

    # The noise clip (c) bounds the perturbation when the range itself is not binding.
    c2 = _small_td3bc(policy_noise=100.0, noise_clip=0.05)
    wide = jnp.full((3,), 1e6)
    a2 = target_actions(ml_collections.FrozenConfigDict(c2), state.actor_target_params, next_obs,
                        -wide, wide, jax.random.PRNGKey(2))
    pi = td3bc._actor(c2, 3).apply({"params": state.actor_target_params}, next_obs)
    dev = np.abs(np.asarray(a2 - pi))
    assert dev.max() <= 0.05 + 1e-6 and dev.max() > 0.049


def test_block_path_equals_per_update_path_without_a_conditional(linear_data):
    """Training chunks run TD3BC as blocks of `policy_delay` updates (no lax.cond); the block
    must give the state that as many `update` calls give, and carry no conditional."""
    c = freeze(_small_td3bc(policy_delay=2, batch_size=64))
    nz = normalization.from_data(linear_data.observations, linear_data.actions)
    tr = table.normalize(linear_data.transitions(), nz)
    low, high = offline_train.action_range(tr.actions)
    state = td3bc.init(c, jax.random.PRNGKey(3), linear_data.obs_dim, linear_data.act_dim, nz, low, high)

    def per_update(config, s, batch):  # the same update, without the `block` attribute
        return td3bc.update(config, s, batch)

    blocks, m_block = offline_train.train_chunk(td3bc.update, c, state, tr, 6)
    single, m_single = offline_train.train_chunk(per_update, c, state, tr, 6)
    assert int(blocks.step) == int(single.step) == 6
    for a, b in zip(jax.tree_util.tree_leaves(blocks), jax.tree_util.tree_leaves(single), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    for k in m_single:
        np.testing.assert_allclose(float(m_block[k]), float(m_single[k]), rtol=1e-5, atol=1e-6)

    def jaxpr(fn):
        return str(jax.make_jaxpr(lambda s: offline_train._chunk(fn, c, s, tr, 6))(state))

    assert " cond[" in jaxpr(per_update)
    assert " cond[" not in jaxpr(td3bc.update)
    # An odd-length chunk cannot be split into blocks: it takes the per-update path, same result.
    odd, _ = offline_train.train_chunk(td3bc.update, c, state, tr, 5)
    odd_single, _ = offline_train.train_chunk(per_update, c, state, tr, 5)
    np.testing.assert_allclose(np.asarray(jax.tree_util.tree_leaves(odd.actor_params)[0]),
                               np.asarray(jax.tree_util.tree_leaves(odd_single.actor_params)[0]))


def test_matmul_precision_reaches_every_dot_of_a_chunk(linear_data):
    c = _small_td3bc(batch_size=64)
    assert c.matmul_precision == "BF16_BF16_F32"  # the default, checked at its row below
    c.matmul_precision = None
    nz = normalization.from_data(linear_data.observations, linear_data.actions)
    tr = table.normalize(linear_data.transitions(), nz)
    low, high = offline_train.action_range(tr.actions)
    state = td3bc.init(freeze(c), jax.random.PRNGKey(6), linear_data.obs_dim,
                       linear_data.act_dim, nz, low, high)

    def dots(config, mark="precision=(Precision.HIGH, Precision.HIGH)"):
        text = str(jax.make_jaxpr(lambda s: offline_train._chunk(
            td3bc.update, freeze(config), s, tr, 4))(state))
        return text.count("dot_general["), text.count(mark)

    n, marked = dots(c)
    assert n > 0 and marked == 0  # None, JAX's default: no precision on the dots
    c.matmul_precision = "tensorfloat32"
    assert dots(c) == (n, n)  # every matmul of the chunk, forward and backward
    c.matmul_precision = "BF16_BF16_F32"  # bfloat16 operands: a dot algorithm, not a Precision
    assert dots(c, "BF16_BF16_F32") == (n, n)
    c.matmul_precision = "tf32"
    with pytest.raises(ValueError, match="matmul_precision"):
        offline_train.train_chunk(td3bc.update, c, state, tr, 4)
