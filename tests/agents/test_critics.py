"""The offline critics: bounded targets, clean inputs, calibration against the data's returns."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from dockjax import normalization
from dockjax.agents import critics, iql, offline_train, td3bc
from dockjax.data import transitions as od

GAMMA = 0.99
BOUNDS = (-3.0, 2.0)  # of a return, in raw reward units


def chain(episodes=64, steps=150, seed=0, dt=0.005):
    """Episodes of a 4-d linear system flown by a deterministic policy of its noisy state, with
    rewards as small as eq. (16)'s (dt times a shaped term) and a bonus where each ends: the
    shape of the docking data at a size a test can learn. Returns the table and its
    Monte-Carlo returns at GAMMA."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (episodes, 4))
    noisy = s + 0.05 * rng.normal(size=s.shape)
    cols = {k: [] for k in ("obs", "next_obs", "clean", "next_clean", "act", "rew", "term")}
    for t in range(steps):  # all episodes side by side; rows come out episode-major below
        a = -0.5 * noisy[:, :2] + 0.1 * noisy[:, 2:]
        s2 = np.concatenate([s[:, :2] + 0.1 * a + 0.02 * rng.normal(size=a.shape),
                             0.9 * s[:, 2:] + 0.1 * s[:, :2]], axis=1)
        noisy2 = s2 + 0.05 * rng.normal(size=s2.shape)
        end = float(t == steps - 1)
        reward = dt * (2.0 - np.linalg.norm(s2, axis=1)) + end
        for k, v in zip(cols, (noisy, noisy2, s, s2, a, reward, np.full(episodes, end)),
                        strict=True):
            cols[k].append(v)
        s, noisy = s2, noisy2
    f = {k: np.swapaxes(np.asarray(v, np.float32), 0, 1).reshape(episodes * steps, -1)
         for k, v in cols.items()}
    f["rew"], f["term"] = f["rew"][:, 0], f["term"][:, 0]
    n = len(f["rew"])
    tr = od.make(f["obs"], f["act"], f["rew"], f["next_obs"], f["term"], np.zeros(n),
                 critic_observations=f["clean"], next_critic_observations=f["next_clean"])
    return tr, od.discounted_returns(tr.rewards, tr.terminated, tr.truncated, GAMMA)


@pytest.fixture(scope="module")
def chain_data():
    tr, mc = chain()
    nz = normalization.from_data(tr.observations, tr.actions)
    clean_nz = normalization.from_data(tr.critic_observations, tr.actions)
    return od.normalize(tr, nz, clean_nz), mc


def _small(module, **overrides):
    c = module.default_config()
    c.hidden_sizes, c.batch_size, c.matmul_precision = (64, 64), 256, None
    c.update(overrides)
    return c


def _init(module, config, data):
    low, high = offline_train.action_range(data.actions)
    return module.init(config, jax.random.PRNGKey(0), data.obs_dim, data.act_dim, None, low, high,
                       BOUNDS)


def _fitted(module, data, softness):
    """(config, data fitted to it, fresh state) of a small `module` learner whose critics'
    outputs are bounded with `softness` (None: targets clipped alone)."""
    c = _small(module)
    c.critic.output_softness = softness
    data = offline_train.fit_to_learner(c, data)
    return c, data, _init(module, c, data)


def _blow_up(params, factor):
    """Critic parameters whose output layer is `factor` times larger: Q of order 1e4."""
    def scale(path, x):
        names = [getattr(k, "key", "") for k in path]
        return x * factor if "out" in names else x
    return jax.tree_util.tree_map_with_path(scale, params)


@pytest.mark.parametrize("softness", [0.01, None], ids=["bounded-outputs", "clip-alone"])
def test_td3bc_targets_stay_inside_the_return_bounds_when_q_explodes(chain_data, softness):
    c, data, state = _fitted(td3bc, chain_data[0], softness)
    state = state.replace(critic_target_params=_blow_up(state.critic_target_params, 1e5))
    frozen = ml_collections.FrozenConfigDict(c)
    q = critics.twin_critics(c).apply({"params": state.critic_target_params},
                               data.critic_observations[:512], data.actions[:512])
    assert float(jnp.max(jnp.abs(q))) > 1e4  # the critic really is far out
    y = jax.jit(td3bc.critic_targets, static_argnums=0)(
        frozen, state, jax.tree.map(lambda x: x[:512], data), jax.random.PRNGKey(1))
    low, high = (c.critic.reward_scale * b for b in BOUNDS)
    assert float(jnp.min(y)) >= low and float(jnp.max(y)) <= high
    # Pressed against a bound: exactly by the clip alone; within a step's reward and the caps'
    # width of it when the outputs are bounded too.
    near = pytest.approx if softness is None else (lambda b: pytest.approx(b, abs=0.01 * (high - low)))
    assert float(jnp.min(y)) == near(low) or float(jnp.max(y)) == near(high)


@pytest.mark.parametrize("softness", [0.01, None], ids=["bounded-outputs", "clip-alone"])
def test_iql_targets_stay_inside_the_return_bounds_when_v_explodes(chain_data, softness):
    c, data, state = _fitted(iql, chain_data[0], softness)
    state = state.replace(value_params=_blow_up(state.value_params, 1e5),
                          critic_target_params=_blow_up(state.critic_target_params, 1e5))
    batch = jax.tree.map(lambda x: x[:512], data)
    state, m = jax.jit(iql.update, static_argnums=0)(ml_collections.FrozenConfigDict(c), state,
                                                     batch)
    low, high = (c.critic.reward_scale * b for b in BOUNDS)
    if softness is None:
        assert abs(float(m["v_mean"])) > 1e4
    else:  # V's outputs are bounded like Q's
        assert low <= float(m["v_mean"]) <= high
    # The Q regression's targets were clipped, so one step moved Q toward the bounds, not 1e4.
    y = critics.bellman_targets(c, batch.rewards, batch.terminated, jnp.full((512,), 1e6),
                                state.value_low, state.value_high)
    assert float(jnp.max(y)) == pytest.approx(high) and float(jnp.min(y)) >= low


def test_bounded_values_stay_inside_and_leave_the_interior_alone():
    c = td3bc.default_config()
    low, high = jnp.float32(-600.0), jnp.float32(400.0)
    width = c.critic.output_softness * c.critic.reward_scale
    v = jnp.linspace(-1e5, 1e5, 20001)
    out = critics.bounded_values(c, v, low, high)
    assert float(jnp.min(out)) >= low and float(jnp.max(out)) <= high
    assert bool(jnp.all(jnp.diff(out) >= 0))  # order kept: the actor's argmax is unchanged
    inner = (v > low + 10 * width) & (v < high - 10 * width)
    np.testing.assert_allclose(out[inner], v[inner], atol=1e-3 * width)
    grad = jax.vmap(jax.grad(lambda x: critics.bounded_values(c, x, low, high)))(v[inner])
    assert float(jnp.min(grad)) > 0.999
    # One side unbounded, and the paper's unbounded outputs.
    np.testing.assert_array_equal(critics.bounded_values(c, v, -jnp.inf, jnp.inf), v)
    assert float(jnp.min(critics.bounded_values(c, v, -jnp.inf, high))) < low
    np.testing.assert_array_equal(critics.bounded_values(_paper_config(), v, low, high), v)


def _paper_config():
    c = td3bc.default_config()
    c.critic = critics.paper_critic()
    return c


@pytest.mark.parametrize("module", [td3bc, iql], ids=["td3bc", "iql"])
def test_critic_outputs_stay_inside_the_bounds_when_the_fit_explodes(chain_data, module):
    data, _ = chain_data
    c = _small(module)
    data = offline_train.fit_to_learner(c, data)
    state = _init(module, c, data)
    state = state.replace(critic_params=_blow_up(state.critic_params, 1e5))
    batch = jax.tree.map(lambda x: x[:512], data)
    _, m = jax.jit(module.update, static_argnums=0)(ml_collections.FrozenConfigDict(c), state,
                                                    batch)
    low, high = (c.critic.reward_scale * b for b in BOUNDS)
    assert max(abs(float(m["q_fit_max"])), abs(float(m["q_fit_min"]))) > 1e4  # the fit is far out
    assert low <= float(m["q_min"]) and float(m["q_max"]) <= high  # its values are not


def test_td3bc_critic_sees_the_clean_observation(chain_data):
    data, _ = chain_data
    c = _small(td3bc)
    data = offline_train.fit_to_learner(c, jax.tree.map(lambda x: x[:256], data))
    state = _init(td3bc, c, data)
    key = jax.random.PRNGKey(3)
    y = jax.jit(td3bc.critic_targets, static_argnums=0)(ml_collections.FrozenConfigDict(c), state,
                                                         data, key)
    next_a = td3bc.target_actions(c, state.actor_target_params, data.next_observations,
                                  state.action_low, state.action_high, key)

    def expected(next_obs):
        q = critics.twin_critics(c).apply({"params": state.critic_target_params}, next_obs, next_a)
        q = critics.bounded_values(c, q, state.value_low, state.value_high)
        return critics.bellman_targets(c, data.rewards, data.terminated, jnp.min(q, axis=0),
                                       state.value_low, state.value_high)

    np.testing.assert_allclose(y, expected(data.next_critic_observations), rtol=1e-5, atol=1e-5)
    assert float(jnp.max(jnp.abs(y - expected(data.next_observations)))) > 1e-3
    # With critic.observation = "noisy" the table keeps no clean rows at all.
    c.critic.observation = "noisy"
    assert offline_train.fit_to_learner(c, data).critic_observations is None


def test_iql_value_sees_the_clean_observation(chain_data):
    data, _ = chain_data
    c = _small(iql)
    data = offline_train.fit_to_learner(c, jax.tree.map(lambda x: x[:256], data))
    state = _init(iql, c, data)
    _, m = jax.jit(iql.update, static_argnums=0)(ml_collections.FrozenConfigDict(c), state, data)
    v = iql._value(c).apply({"params": state.value_params}, data.critic_observations)
    v_noisy = iql._value(c).apply({"params": state.value_params}, data.observations)
    assert float(m["v_mean"]) == pytest.approx(float(jnp.mean(v)), rel=1e-5)
    assert abs(float(jnp.mean(v_noisy)) - float(jnp.mean(v))) > 1e-4


def test_a_clean_critic_table_needs_clean_rows(chain_data):
    data, _ = chain_data
    c = _small(td3bc)
    with pytest.raises(ValueError, match="no clean observations"):
        offline_train.fit_to_learner(c, data.replace(critic_observations=None,
                                                     next_critic_observations=None))


def _calibration(module, config, data, mc):
    q = jnp.min(critics.twin_critics(config).apply(
        {"params": data[0].critic_params}, *critics.critic_inputs(config, data[1])[:1],
        data[1].actions), axis=0)
    returns = config.critic.reward_scale * mc
    return float((jnp.mean(q) - jnp.mean(returns)) / jnp.mean(jnp.abs(returns)))


@pytest.mark.optimized
@pytest.mark.parametrize("module", [td3bc, iql], ids=["td3bc", "iql"])
def test_critic_tracks_the_monte_carlo_return(chain_data, module):
    """On data with eq. (16)-sized rewards, Q on the data's own actions comes within 30 % of
    the data's discounted return. (Fast targets and a larger step size fit the test's budget:
    the horizon of gamma = 0.99 takes many target-network moves to cross.) With
    `critics.paper_critic()` and the same budget TD3BC's critic sat at -1.96; IQL's at -0.13,
    so on this data it is the bounds and clean-input tests that tell IQL's two variants apart."""
    data, mc = chain_data
    c = _small(module, tau=0.1, critic_lr=1e-3)
    if module is iql:
        c.value_lr = 1e-3
    table = offline_train.fit_to_learner(c, data)
    state, metrics = offline_train.train_chunk(module.update, c, _init(module, c, table), table,
                                               3000)
    calibration = _calibration(module, c, (state, table), mc)
    assert abs(calibration) < 0.3, calibration
    assert float(metrics["q_max"]) <= c.critic.reward_scale * BOUNDS[1] * 1.05


@pytest.mark.optimized
def test_td3bc_lambda_and_bc_error_stay_small_at_table2_alpha(chain_data):
    """alpha = 2.5 (Table 2): lambda follows the data's returns, not the untrained critic, and
    the actor stays on the data through the first 5 k updates."""
    data, _ = chain_data
    c = _small(td3bc)
    assert c.alpha == 2.5
    table = offline_train.fit_to_learner(c, data)
    state = _init(td3bc, c, table)
    for _ in range(5):
        state, m = offline_train.train_chunk(td3bc.update, c, state, table, 1000)
        assert float(m["lambda"]) < 3.0, m
        assert float(m["bc_mse"]) < 0.3, m


def test_discounted_returns_match_a_loop():
    rng = np.random.default_rng(0)
    r = rng.normal(size=50).astype(np.float32)
    term, trunc = np.zeros(50, np.float32), np.zeros(50, np.float32)
    term[[9, 30]], trunc[[19, 49]] = 1.0, 1.0
    g = np.asarray(od.discounted_returns(r, term, trunc, 0.9))
    want, acc = np.zeros(50), 0.0
    for t in reversed(range(50)):
        acc = r[t] + (0.0 if term[t] or trunc[t] else 0.9 * acc)
        want[t] = acc
    np.testing.assert_allclose(g, want, rtol=1e-5, atol=1e-6)


def test_value_diagnostics_flag_a_critic_out_of_its_bounds():
    rec = {"q_mean": 3.0, "q_max": 12.0, "q_min": -1.0, "mc_mean": 4.0, "mc_abs_mean": 5.0}
    out = offline_train.value_diagnostics(rec, (-2.0, 10.0))
    assert out["q_abs_max"] == 12.0 and out["q_out_of_bounds"] == 1.0
    assert out["q_calibration"] == pytest.approx(-0.2)
    assert offline_train.value_diagnostics({**rec, "q_max": 9.0}, (-2.0, 10.0))["q_out_of_bounds"] == 0.0


def test_value_diagnostics_flag_a_fit_diverging_under_its_cap():
    bounds = (-2.0, 10.0)
    slack = offline_train.FIT_SLACK * (bounds[1] - bounds[0])
    rec = {"q_mean": 3.0, "q_max": 9.9, "q_min": -1.0, "q_fit_min": -1.5}
    near = offline_train.value_diagnostics({**rec, "q_fit_max": 10.0 + 0.5 * slack}, bounds)
    far = offline_train.value_diagnostics({**rec, "q_fit_max": 10.0 + 2 * slack}, bounds)
    assert near["q_out_of_bounds"] == far["q_out_of_bounds"] == 0.0  # the outputs are inside
    assert near["q_fit_diverged"] == 0.0 and far["q_fit_diverged"] == 1.0
    low = offline_train.value_diagnostics({**rec, "q_fit_max": 9.0, "q_fit_min": -2.0 - 2 * slack}, bounds)
    assert low["q_fit_diverged"] == 1.0


def test_calibration_warning_only_at_the_end_and_only_past_the_slack():
    slack, total = offline_train.CALIBRATION_SLACK, 1000
    off = {"step": total, "q_calibration": slack + 0.05}
    line = offline_train.calibration_warning("[td3bc]", off, total)
    assert line.startswith("[td3bc] warning:") and "above" in line and f"{slack + 0.05:+.2f}" in line
    below = {**off, "q_calibration": -slack - 0.1}
    assert "below" in offline_train.calibration_warning("[iql]", below, total)
    assert offline_train.calibration_warning("[td3bc]", {**off, "step": total - 1}, total) is None
    assert offline_train.calibration_warning("[td3bc]", {**off, "q_calibration": slack - 0.01}, total) is None
    assert offline_train.calibration_warning("[bc]", {"step": total}, total) is None  # no critic
