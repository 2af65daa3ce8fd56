import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dockjax import evaluate, memory_maps, normalization, policy, robustness, rollout
from dockjax.agents.networks import Actor
from dockjax.sim import FAILURE_NAMES, DockingEnv, parse_overrides
from dockjax.training import side_by_side

STEPS = 150
# test_counts_match_python_loop's batch, the sweep test's (2 x 5) and the suite test's (10 x 1):
# one compiled program for the three.
COUNT_EPISODES = 10


def _spinning_policy():
    """Hover, plus a constant body-rate command on B drawn per episode from its start: some
    episodes tip over (tilt failures), the rest time out at the horizon."""

    def init_carry(params, state):
        b = state.info["clean_obs"][24:27]
        return jnp.stack([jnp.sin(97.0 * b[0] + 13.0 * b[1]), jnp.cos(71.0 * b[2] + b[1])]) * 1.6

    def fn(params, carry, state, key):
        action = jnp.zeros(8).at[5].set(carry[0]).at[6].set(carry[1])
        return action, carry

    return evaluate.PolicySpec(fn=fn, init_carry=init_carry, params=None)


@pytest.fixture(scope="module")
def env():
    return DockingEnv()


def test_counts_match_python_loop(env):
    spec = _spinning_policy()
    n = COUNT_EPISODES
    keys = jax.random.split(jax.random.PRNGKey(4), n)
    cond = evaluate.repeated(evaluate.condition(), n)
    out = evaluate.make_run(env, spec, STEPS)(None, keys, cond)
    summary = evaluate.summarize(out)

    one = jax.jit(functools.partial(rollout.rollout, env, spec.fn), static_argnums=(4, 5))
    counts = {name: 0 for name in evaluate.CAUSES}
    successes = 0
    for i in range(n):
        s = env.reset_with(keys[i])
        batch = jax.tree.map(lambda x: x[None], s)
        carry = spec.init_carry(None, s)[None]
        _, _, tr = one(None, carry, batch, jax.random.fold_in(keys[0], 7), STEPS, True)
        done = np.asarray(tr.terminated[:, 0] + tr.truncated[:, 0]) > 0
        if not done.any():
            counts["timeout"] += 1
            continue
        t = int(np.argmax(done))
        if tr.success[t, 0]:
            successes += 1
        elif tr.truncated[t, 0]:
            counts["timeout"] += 1
        else:
            counts[FAILURE_NAMES[int(tr.failure[t, 0])]] += 1
    assert summary["episodes"] == n
    assert summary["failures"] == counts
    assert round(summary["success_rate"] * n) == successes
    assert counts["tilt"] > 0 and counts["timeout"] > 0  # the test sees both kinds


def test_wilson_interval_known_values():
    lo, hi = evaluate.wilson_interval(8, 10)
    assert math.isclose(lo, 0.4902, abs_tol=1e-3) and math.isclose(hi, 0.9433, abs_tol=1e-3)
    lo, hi = evaluate.wilson_interval(0, 50)
    assert lo == 0.0 and math.isclose(hi, 0.0713, abs_tol=1e-3)
    lo, hi = evaluate.wilson_interval(1000, 1000)
    assert hi == 1.0 and lo > 0.996
    for n in (1, 7, 200, 1000, 4096):  # the interval always holds its own estimate
        for k in sorted({0, 1, n // 3, n - 1, n}):
            lo, hi = evaluate.wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)
    assert evaluate.wilson_interval(0, 1000)[0] == 0.0


def test_sweep_conditions_in_one_call(env):
    spec = _spinning_policy()
    conds = [evaluate.condition(), evaluate.condition(noise=1.0, box_scale=0.0, mass_scale=1.2)]
    # 2 x 5 episodes: the batch of test_counts_match_python_loop, so that the compiled program
    # is the same one (a hit in the compilation cache instead of another MJX compile).
    res = evaluate.sweep(env, spec, conds, episodes=COUNT_EPISODES // 2, seed=0, num_steps=STEPS)
    assert len(res) == 2 and all(r["episodes"] == COUNT_EPISODES // 2 for r in res)
    # box_scale 0 puts every B at the box centre: all five spin identically.
    cnt = res[1]["failures"]
    assert max(cnt.values()) == COUNT_EPISODES // 2
    s = env.reset_with(jax.random.PRNGKey(0), 0.0, 1.0, 1.2)
    np.testing.assert_allclose(np.asarray(s.pipeline_state.data.qpos[7:10]),
                               0.5 * (np.asarray(env.config.b_start_low) +
                                      np.asarray(env.config.b_start_high)), atol=1e-6)
    assert float(jnp.abs(s.obs - s.info["clean_obs"]).max()) > 0


def test_suite_rows_are_their_stresses(env):
    named = dict(evaluate.suite_conditions(env))
    assert len(named) == len(evaluate.ROBUST_SUITE) and "nominal" in named
    nominal = named["nominal"].dynamics
    np.testing.assert_array_equal(nominal.noise_scale, 1.0)  # the suite flies with noise on
    np.testing.assert_array_equal(nominal.mass_scale, [1.0, 1.0])
    np.testing.assert_array_equal(named["B +20% mass"].dynamics.mass_scale, np.float32([1.0, 1.2]))
    # 10 and 20 ms at the 5 ms control step.
    assert int(named["latency 10 ms"].dynamics.latency) == 2
    assert int(named["latency 20 ms"].dynamics.latency) == 4
    np.testing.assert_array_equal(named["noise x3"].dynamics.noise_scale, 3.0)
    both = named["all at once"].dynamics
    assert float(both.gust_std) == 1.0 and float(both.drift_std) == np.float32(0.05)
    assert int(both.latency) == 2 and float(both.motor_tau_scale[1]) == 1.5
    # A row changes only its own factor.
    for name in ("gusts 2 m/s", "A drifting 5 cm", "motors 1.5x slower"):
        d = named[name].dynamics
        changed = [f for f in evaluate.dynamics_lib.SHAPES
                   if not np.array_equal(getattr(d, f), getattr(nominal, f))]
        assert len(changed) == 1, (name, changed)
    short = env.variant(max_latency_steps=2)
    with pytest.raises(ValueError, match="max_latency_steps"):
        evaluate.suite_conditions(short)
    with pytest.raises(ValueError, match="no Dynamics field"):
        evaluate.condition(gusts=1.0)


def test_suite_runs_every_condition_in_one_call(env, tmp_path):
    """The suite's ten rows, one episode each: the counts test's batch, so its program."""
    spec = _spinning_policy()
    assert len(evaluate.ROBUST_SUITE) == COUNT_EPISODES
    results = robustness.run(env, {"spin": spec, "spin again": spec}, {}, episodes=1, seed=3,
                             num_steps=STEPS)
    assert list(results) == ["spin", "spin again"]
    assert list(results["spin"]) == [n for n, _ in evaluate.ROBUST_SUITE]
    assert results["spin"] == results["spin again"]  # the same starts for every policy
    assert all(r["episodes"] == 1 for r in results["spin"].values())
    md, csv_path, png = robustness.write(results, str(tmp_path))
    text = open(md).read()
    assert "| spin |" in text and "latency 20 ms" in text
    rows = open(csv_path).read().splitlines()
    assert len(rows) == 1 + 2 * COUNT_EPISODES and rows[0].startswith("policy,condition")
    assert open(png, "rb").read(4) == b"\x89PNG"


def test_cli_rejects_bad_flags(capsys):
    with pytest.raises(SystemExit):
        evaluate.main(["--episodes=0"])
    assert "--episodes=0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--policy=actor"])
    capsys.readouterr()
    # An env override is checked by name and type before any env is built.
    with pytest.raises(SystemExit):
        evaluate.main(["--env=solver_ls_iteratons=3"])
    assert "solver_ls_iteratons" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--env=solver_ls_iterations=three"])
    assert "must be of type int" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--suite=robust", "--env=randomization.enabled=true"])
    assert "randomization.enabled with --suite" in capsys.readouterr().err


def test_a_randomized_condition_draws_each_episode_an_airframe(env):
    """Drawn airframes differ from episode to episode inside the config's ranges, keep the
    condition's sensor noise, and leave the start where a fixed condition puts it."""
    n = 64
    keys = jax.random.split(jax.random.PRNGKey(8), n)
    reset = jax.jit(jax.vmap(lambda k, c: env.reset_with(k, c.box_scale, dynamics=c.dynamics)))

    def start(keys, cond):
        return reset(keys, evaluate.draw_airframes(env, keys, cond))

    drawn = start(keys, evaluate.repeated(evaluate.randomized_condition(noise=1.0), n))
    fixed = start(keys, evaluate.repeated(evaluate.condition(noise=1.0), n))
    r = env.config.randomization
    mass = np.asarray(drawn.pipeline_state.dynamics.mass_scale)
    assert np.all((mass[:, 1] >= r.mass_b[0]) & (mass[:, 1] <= r.mass_b[1])) and mass[:, 1].std() > 0.05
    lag = np.asarray(drawn.pipeline_state.dynamics.latency)
    assert set(lag.tolist()) == set(range(r.latency_steps[0], r.latency_steps[1] + 1))
    noise = np.asarray(drawn.pipeline_state.dynamics.noise_scale)
    assert np.all((noise >= r.noise_scale[0]) & (noise <= r.noise_scale[1])) and noise.std() > 0.1
    quiet = start(keys, evaluate.repeated(evaluate.randomized_condition(noise=0.0), n))
    np.testing.assert_array_equal(quiet.pipeline_state.dynamics.noise_scale, 0.0)
    np.testing.assert_array_equal(quiet.pipeline_state.dynamics.mass_scale, mass)
    np.testing.assert_array_equal(fixed.pipeline_state.dynamics.mass_scale, 1.0)
    np.testing.assert_array_equal(drawn.pipeline_state.data.qpos, fixed.pipeline_state.data.qpos)


def test_summary_json_keys():
    out = {"success": np.array([1, 0, 1, 0]), "steps": np.array([900, 40, 1100, 2000]),
           "failure": np.array([0, 1, 0, 0]), "timeout": np.array([0, 0, 0, 1])}
    r = evaluate.summarize(out)
    assert set(r) >= {"success_rate", "ci_low", "ci_high", "mean_steps", "episodes", "failures"}
    assert r["success_rate"] == 0.5 and r["mean_steps"] == 1000.0
    assert r["failures"]["tilt"] == 1 and r["failures"]["timeout"] == 1
    json.dumps(r)


def _policy_file(env, tmp_path, meta, env_config=None):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(256, env.observation_size)).astype(np.float32)
    act = rng.normal(size=(256, env.action_size)).astype(np.float32) * 3.0 + 1.0
    nz = normalization.from_data(obs, act)
    actor = Actor(action_dim=env.action_size, hidden_sizes=(16, 16))
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, env.observation_size)))["params"]
    path = str(tmp_path / "p.npz")
    policy.save_policy(path, params, nz, meta, env_config=env_config)
    return path, params, nz, obs


def test_sampled_policy_draws_around_the_mean(env, tmp_path):
    """--sample acts as PPO does in training: N(mean, exp(log_std)) in the normalised space."""
    _, params, nz, obs = _policy_file(env, tmp_path, {})
    log_std = np.full(env.action_size, -0.5, np.float32)
    spec = evaluate.gaussian_spec(params, nz, log_std)
    state = type("S", (), {"obs": jnp.asarray(obs[0])})()
    keys = jax.random.split(jax.random.PRNGKey(1), 4000)
    acts = jax.vmap(lambda k: spec.fn(spec.params, jnp.zeros(()), state, k)[0])(keys)
    mean = np.asarray(policy.act(params, nz, obs[0]))
    a_n = (np.asarray(acts) - np.asarray(nz.act_mean)) / np.asarray(nz.act_std)
    m_n = (mean - np.asarray(nz.act_mean)) / np.asarray(nz.act_std)
    np.testing.assert_allclose(a_n.mean(0), m_n, atol=0.05)
    np.testing.assert_allclose(a_n.std(0), np.exp(-0.5), rtol=0.06)
    again = spec.fn(spec.params, jnp.zeros(()), state, keys[0])[0]
    np.testing.assert_array_equal(np.asarray(again), np.asarray(acts[0]))


def test_cli_sample_needs_a_log_std(env, tmp_path, capsys):
    path, *_ = _policy_file(env, tmp_path, {"algo": "td3bc"}, env_config=env.config)
    assert evaluate.main([f"--checkpoint={path}", "--sample", "--episodes=2"]) == 2
    err = capsys.readouterr().err
    assert "log_std" in err and path in err and "leave --sample out" in err
    assert "warning" not in err  # trained in this very env
    with pytest.raises(SystemExit):
        evaluate.main(["--sample"])  # the expert has no log_std either


def test_actors_in_one_call_are_their_own_sweeps(env):
    """Two actors evaluated side by side get what each gets alone: one tips B over with a
    steady body-rate command, the other hovers to the horizon."""
    nz = normalization.identity(env.observation_size, env.action_size)
    actor = Actor(action_dim=env.action_size, hidden_sizes=(16, 16))
    init = lambda k: actor.init(jax.random.PRNGKey(k), jnp.zeros((1, env.observation_size)))["params"]
    spinner = jax.tree.map(lambda x: 1e-3 * x, init(0))
    spinner["out"]["bias"] = spinner["out"]["bias"].at[5].set(1.6)
    hover = jax.tree.map(jnp.zeros_like, init(1))
    actors = [(spinner, nz), (hover, nz)]
    conds = [evaluate.condition(), evaluate.condition(noise=1.0)]
    together = evaluate.sweep_actors(env, actors, conds, episodes=3, seed=2, num_steps=STEPS)
    # One actor alone is enough to compare episodes (each alone sweep is another compile); the
    # other's opposite outcome shows that each actor drove its own envs.
    alone = evaluate.sweep(env, evaluate.actor_spec(spinner, nz), conds, episodes=3, seed=2,
                           num_steps=STEPS)
    assert together[0] == alone
    assert all(r["failures"]["tilt"] == 3 for r in together[0])
    assert all(r["failures"]["timeout"] == 3 for r in together[1])
    with pytest.raises(ValueError, match="differ in their parameter trees or shapes"):
        small = Actor(action_dim=env.action_size, hidden_sizes=(8,))
        evaluate.sweep_actors(env, actors[:1] + [(small.init(
            jax.random.PRNGKey(0), jnp.zeros((1, env.observation_size)))["params"], nz)],
            conds, episodes=1)


def test_actors_on_their_own_episodes_in_one_call_fly_what_each_flies_alone(env):
    """Two actors side by side, each on the starts of its own seed (a pipeline's seeds):
    each one's episodes are those of its own call (one tips B over, the other hovers to the
    horizon)."""
    nz = normalization.identity(env.observation_size, env.action_size)
    actor = Actor(action_dim=env.action_size, hidden_sizes=(16, 16))
    params = actor.init(jax.random.PRNGKey(0), jnp.zeros((1, env.observation_size)))["params"]
    spinner = jax.tree.map(lambda x: 1e-3 * x, params)
    spinner["out"]["bias"] = spinner["out"]["bias"].at[5].set(1.6)
    hover = jax.tree.map(jnp.zeros_like, params)
    run = evaluate.make_run(env, evaluate.actor_spec(spinner, nz), STEPS)
    def episodes_of(seed):  # as the offline stage's progress evaluations draw them
        keys = jax.random.split(jax.random.PRNGKey(seed), 6)
        cond = evaluate.repeated(evaluate.env_condition(env, 1.0), 6)
        return keys, evaluate.draw_airframes(env, keys, cond)

    episodes = [episodes_of(seed) for seed in (2, 5)]
    together = evaluate.actors_on_own_episodes(run)(
        side_by_side.stack([(spinner, nz), (hover, nz)]), *side_by_side.stack(episodes))
    for j, actor_params in enumerate((spinner, hover)):
        alone = run((actor_params, nz), *episodes[j])
        for k in alone:
            np.testing.assert_array_equal(np.asarray(together[k][j]), np.asarray(alone[k]), k)
    assert np.all(np.asarray(together["failure"][0]) > 0)
    assert np.all(np.asarray(together["timeout"][1]))


def test_a_policy_of_another_env_is_run_with_a_warning(env, tmp_path, capsys):
    other = env.config.copy_and_resolve_references()
    other.mass = 3.0
    path, *_ = _policy_file(env, tmp_path, {"algo": "td3bc"}, env_config=other)
    assert evaluate.main([f"--checkpoint={path}", "--sample", "--episodes=2"]) == 2
    err = capsys.readouterr().err.splitlines()
    warning = [line for line in err if line.startswith("warning:")]
    assert len(warning) == 1 and path in warning[0] and "another env config" in warning[0]
    reward_only = env.config.copy_and_resolve_references()
    reward_only.alpha_force = 0.25  # the reward does not decide what the policy meets
    _, _, meta = policy.load_policy(_policy_file(env, tmp_path, {}, env_config=reward_only)[0])
    assert evaluate.env_mismatch(path, meta, env) is None


def test_a_policy_trained_under_randomized_airframes_gets_a_note_not_a_warning(env, tmp_path):
    randomized = env.config.copy_and_resolve_references()
    randomized.randomization.enabled = True
    path, *_ = _policy_file(env, tmp_path, {"algo": "td3bc"}, env_config=randomized)
    _, _, meta = policy.load_policy(path)
    line = evaluate.env_mismatch(path, meta, env)
    assert line is not None and line.startswith("note:") and "env.randomization" in line
    heavier = randomized.copy_and_resolve_references()
    heavier.mass = 3.0  # another world, randomized or not
    path, *_ = _policy_file(env, tmp_path, {"algo": "td3bc"}, env_config=heavier)
    _, _, meta = policy.load_policy(path)
    assert evaluate.env_mismatch(path, meta, env).startswith("warning:")


def test_the_warning_names_the_fields_a_sidecar_env_differs_in(env, tmp_path):
    """With the trained env config in the JSON beside the file, the warning names what differs
    and the --env flag that flies the policy in its own world, which parses."""
    other = env.config.copy_and_resolve_references()
    other.mixer, other.thrust_estimation_rate = "yaw_last", 20.0
    path, *_ = _policy_file(env, tmp_path, {"algo": "td3bc"}, env_config=other)
    _, _, meta = policy.load_policy(path)
    assert "differs in" not in evaluate.env_mismatch(path, meta, env)  # no JSON beside it yet
    with open(path[:-len(".npz")] + ".json", "w") as f:
        json.dump({"env": other.to_dict()}, f)
    line = evaluate.env_mismatch(path, meta, env)
    assert "mixer ('yaw_last' there, 'clip' here)" in line and "thrust_scale_limits" not in line
    flag = line.split("--env=")[1].split(" ")[0]
    assert parse_overrides(flag) == {"mixer": "yaw_last", "thrust_estimation_rate": 20.0}


def test_policies_are_grouped_by_architecture(env, monkeypatch):
    """One sweep_actors call per architecture, each actor's summaries under its name."""
    nz = normalization.identity(env.observation_size, env.action_size)
    init = lambda hidden: Actor(action_dim=env.action_size, hidden_sizes=hidden).init(
        jax.random.PRNGKey(0), jnp.zeros((1, env.observation_size)))["params"]
    actors = {"a": (init((16, 16)), nz), "small": (init((8,)), nz), "b": (init((16, 16)), nz)}
    calls = []

    def fake(env_, group, conditions, episodes, seed, num_steps, log):
        calls.append([np.shape(p["hidden_0"]["kernel"]) for p, _ in group])
        return [[{"n": len(calls), "i": i}] for i in range(len(group))]

    monkeypatch.setattr(evaluate, "sweep_actors", fake)
    done = list(evaluate.sweep_policies(env, actors, [evaluate.condition()], episodes=4))
    assert calls == [[(42, 16), (42, 16)], [(42, 8)]]
    assert done == [{"a": [{"n": 1, "i": 0}], "b": [{"n": 1, "i": 1}]}, {"small": [{"n": 2, "i": 0}]}]


def test_a_crowded_process_makes_its_runs_anew(env, monkeypatch):
    """The memo of jitted runs is kept until the process nears its limit of memory mappings
    (dockjax.memory_maps); then the runs, and the programs they hold, go."""
    spec = _spinning_policy()
    first = evaluate.make_run(env, spec, STEPS)
    assert evaluate.make_run(env, spec, STEPS) is first
    monkeypatch.setattr(memory_maps, "crowded", lambda fraction=0.5: True)
    assert evaluate.make_run(env, spec, STEPS) is not first
