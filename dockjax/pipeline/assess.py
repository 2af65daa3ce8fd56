"""The stages that fly the policies: evaluate (every policy, noise off and on) and report
(Table 4, one seed's and across the seeds; the figures; the robustness suite; the sim-to-sim
check), with the job that compiles their programs during the baselines stage."""

from __future__ import annotations

import concurrent.futures
import functools
import json
import os
import time

import jax
import mujoco
import numpy as np

from dockjax import data, evaluate, expert, progress, render, report, robustness, rollout, sim2sim
from dockjax.agents import networks
from dockjax.pipeline.ahead import run_all
from dockjax.pipeline.layout import Seed, write_json
from dockjax.pipeline.plan import ALGO_TYPE, BASELINES, DISPLAY, finetune_runs
from dockjax.policy import load_policy
from dockjax.sim import host


def _tagged(stage: str, log):
    """`log` with each line tagged by its stage, as the stages' own lines are."""
    return lambda m: log(f"[{stage}] {m}")


def _load_actor(env, path: str):
    return load_policy(path, obs_dim=env.observation_size, act_dim=env.action_size)[:2]


def _eval_conditions() -> list[evaluate.Condition]:
    """Table 4's two conditions: sensor noise off, then on."""
    return [evaluate.condition(0.0), evaluate.condition(1.0)]


def _evaluated(workdir: str) -> dict:
    """What WORKDIR/eval.json holds already (a resumed run's), by policy name."""
    out = os.path.join(workdir, "eval.json")
    if not os.path.exists(out):
        return {}
    with open(out) as f:
        return json.load(f)


def stage_evaluate(config, env, workdir, policies: dict[str, str], log) -> dict:
    out = os.path.join(workdir, "eval.json")
    results = _evaluated(workdir)
    conds = _eval_conditions()
    seed = config.seed + 1000
    todo = {}
    for name in ["expert"] + list(policies):
        if name in results:
            log(f"[evaluate] {name}: found in {out}: skipped")
        else:
            todo[name] = None if name == "expert" else policies[name]
    loaded = {n: _load_actor(env, p) for n, p in todo.items() if p is not None}
    # Actors of one architecture share one call, each on the episodes it would get alone: one
    # policy's 2000 episodes leave most of a GPU idle.
    groups = ([["expert"]] if "expert" in todo else []) + evaluate.by_architecture(loaded)
    for names in groups:
        t0 = time.perf_counter()
        if names == ["expert"]:
            runs = [evaluate.sweep(env, evaluate.expert_spec(env, config.expert.policy), conds,
                                   config.eval.episodes, seed=seed, log=_tagged("evaluate", log))]
        else:
            runs = evaluate.sweep_actors(env, [loaded[n] for n in names], conds,
                                         config.eval.episodes, seed=seed, log=_tagged("evaluate", log))
        seconds = time.perf_counter() - t0
        for name, (off, on) in zip(names, runs, strict=True):
            results[name] = {"noise_off": off, "noise_on": on, "seconds": seconds}
            if len(names) > 1:
                results[name]["evaluated_with"] = names  # one call: seconds is the group's
            log(f"[evaluate] {name}: noise off {off['success_rate']:.1%}, on {on['success_rate']:.1%} "
                f"({config.eval.episodes} episodes each, {seconds:.0f} s"
                + (f" for {len(names)} policies side by side)" if len(names) > 1 else ")"))
        write_json(out, results)  # after each call, so a kill loses at most one
        for name in names:
            meta_path = todo[name] and todo[name][:-4] + ".json"  # the expert has no file
            if meta_path and os.path.exists(meta_path):
                with open(meta_path) as f:
                    meta = json.load(f)
                meta["evaluation"] = results[name]
                write_json(meta_path, meta)
    return results


def _figures(config, env, workdir, policies: dict[str, str], log) -> list[str]:
    """Figs. 7-9 and a video from one noisy expert docking; Fig. 6 from the PPO log; the
    robustness heat-map from one sweep of the best policy over start-box scale x noise."""
    fig_dir = os.path.join(workdir, "figures")
    os.makedirs(fig_dir, exist_ok=True)
    written = []
    roll, args, what = _figure_flight(config, env)
    _, _, traj = progress.compiled(roll, args, what, _tagged("report", log),
                                   static_argnums=_FLIGHT_STATIC)(*args)
    traj = jax.device_get(traj)
    c = env.config
    written.append(report.fig7_noise(traj, 0, os.path.join(fig_dir, "fig7_noise.png"), dt=env.dt))
    written.append(report.fig8_force(traj, 0, os.path.join(fig_dir, "fig8_force.png"),
                                     f_target=c.force_target, dt=env.dt))
    written.append(report.fig9_alignment(traj, 0, os.path.join(fig_dir, "fig9_alignment.png"),
                                         success_depth=c.success_depth,
                                         success_lateral=c.success_lateral, dt=env.dt))
    if config.report.video:
        try:
            n = int(np.asarray(traj.valid[:, 0]).sum())
            written.append(render.render_episode(env, _qpos_from_obs(env, traj.clean_obs[:n, 0]),
                                                 os.path.join(fig_dir, "docking")))
        except render.RenderUnavailable as e:
            log(f"[report] no video: {e}")
    ppo_log = os.path.join(workdir, "ppo", "metrics.jsonl")
    if os.path.exists(ppo_log):
        with open(ppo_log) as f:
            recs = [json.loads(line) for line in f if line.strip()]
        steps = [r.get("env_steps", r.get("step")) for r in recs]
        reward = [r.get("reward_mean") for r in recs]
        entropy = [r.get("entropy") for r in recs]
        if all(v is not None for v in reward + entropy):
            written.append(report.fig6_finetune(steps, reward, entropy,
                                                os.path.join(fig_dir, "fig6_finetune.png")))
    curves = baseline_curves(workdir)
    if curves:
        written.append(report.fig5_curves(curves, os.path.join(fig_dir, "fig5_baselines.png")))
    best, spec = _heatmap_policy(config, env, policies)
    boxes, noises = list(config.report.box_scales), list(config.report.noise_scales)
    res = evaluate.sweep(env, spec, _heatmap_conditions(config), config.report.heatmap_episodes,
                         seed=config.seed + 2000, log=_tagged("report", log))
    grid = np.array([r["success_rate"] for r in res]).reshape(len(noises), len(boxes))
    written.append(report.robustness_heatmap(grid, [f"{b:g}" for b in boxes],
                                             [f"{n:g}" for n in noises],
                                             os.path.join(fig_dir, f"robustness_{best}.png")))
    return written


_FLIGHT_STATIC = (4, 5)  # rollout's steps and record


@functools.lru_cache(maxsize=2)
def _flight_roll(env):
    # One jitted function an env (as the runner's `_docking_env` hands out one env a
    # config), so that the program compiled ahead (evaluation_compile_job) is the one the
    # report's call finds.
    return jax.jit(functools.partial(rollout.rollout, env, expert.policy),
                   static_argnums=_FLIGHT_STATIC)


def _figure_flight(config, env):
    """Figs. 7-9's flight: one noisy expert episode from the centre of B's start box,
    recorded; (jitted rollout, its arguments, what its compile lines call it)."""
    params = expert.make_params(config.expert.policy, env)
    centre = 0.5 * (np.asarray(env.config.b_start_low) + np.asarray(env.config.b_start_high))
    s = env.reset_to(jax.random.PRNGKey(config.seed), jax.numpy.asarray(centre), 1.0)
    batch = jax.tree.map(lambda x: x[None], s)
    carry = jax.tree.map(lambda x: x[None], expert.init_carry(params, s))
    steps = int(env.config.max_steps)
    return (_flight_roll(env), (params, carry, batch, jax.random.PRNGKey(0), steps, True),
            f"the figures' expert flight ({steps} steps, recorded)")


def _compile_flight(config, env) -> None:
    roll, args, what = _figure_flight(config, env)
    progress.compiled(roll, args, what, lambda _line: None, static_argnums=_FLIGHT_STATIC)


def _heatmap_policy(config, env, policies: dict[str, str]) -> tuple[str, evaluate.PolicySpec]:
    """The heat-map's policy: the fine-tune, else TD3BC, else IQL, else the expert."""
    best = next((n for n in ("td3bc_ppo", "td3bc", "iql") if n in policies
                 and os.path.exists(policies[n])), None)
    if best is None:
        return "expert", evaluate.expert_spec(env, config.expert.policy)
    return best, evaluate.actor_spec(*_load_actor(env, policies[best]))


def _heatmap_conditions(config) -> list[evaluate.Condition]:
    """The heat-map's cells, noise scale by start-box scale."""
    return [evaluate.condition(nz, bx) for nz in config.report.noise_scales
            for bx in config.report.box_scales]


def evaluation_compile_job(seeds: list[Seed], env, stages: list[str]):
    """A job that compiles the programs the evaluate stage, the report's heat-map and its
    robustness suite will fly, for the pipeline to run during the fine-tune and the baselines,
    whose host idles (None when nothing is left to fly). For a policy not trained yet, one of
    the shapes its export will have stands in: the actor a fine-tune starts from, a fresh
    actor of the baselines' config."""
    s, c = seeds[0], seeds[0].config
    names = [*c.offline.algos, *finetune_runs(c), *c.baselines.runs]
    paths = {n: os.path.join(s.workdir, "policies", f"{n}.npz") for n in names}
    actors = {n: _load_actor(env, p) for n, p in paths.items() if os.path.exists(p)}
    if c.finetune.init_from in actors:
        for n in finetune_runs(c):
            actors.setdefault(n, actors[c.finetune.init_from])
    stand_in = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), networks.actor_shapes(
        c.baselines.ppo.actor_hidden_sizes, env.observation_size, env.action_size))
    normalizer = data.normalizer_of(s.dataset_stats())  # what a fresh baseline's export holds
    for n in c.baselines.runs:
        actors.setdefault(n, (stand_in, normalizer))
    expert_spec = evaluate.expert_spec(env, c.expert.policy)
    jobs = []
    if "evaluate" in stages:
        done = _evaluated(s.workdir)
        left = {n: a for n, a in actors.items() if n not in done}
        if "expert" not in done:
            jobs.append(functools.partial(evaluate.compile_sweep, env, expert_spec,
                                          _eval_conditions(), c.eval.episodes))
        jobs += [functools.partial(evaluate.compile_sweep_actors, env, [left[n] for n in g],
                                   _eval_conditions(), c.eval.episodes)
                 for g in evaluate.by_architecture(left)]
    if "report" in stages and c.report.figures and not os.path.exists(
            os.path.join(s.workdir, "figures", "fig9_alignment.png")):
        jobs.append(functools.partial(_compile_flight, c, env))
        jobs.append(functools.partial(evaluate.compile_sweep, env, _heatmap_policy(c, env, paths)[1],
                                      _heatmap_conditions(c), c.report.heatmap_episodes))
    if "report" in stages and c.report.robust_episodes > 0 and not os.path.exists(
            os.path.join(s.workdir, "robustness.md")):
        jobs.append(functools.partial(robustness.compile, env, {"expert": expert_spec},
                                      suite_policies(c, actors), c.report.robust_episodes))
    return functools.partial(run_all, jobs) if jobs else None


def baseline_curves(workdir: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Fig. 5's data: episode return against env steps of each baseline run, a curriculum's
    two stages joined end to end on one step axis."""
    curves = {}
    for name in BASELINES:
        steps, returns, offset = [], [], 0
        for sub in ((), ("stage1",), ("stage2",)):
            path = os.path.join(workdir, "baselines", name, *sub, "metrics.jsonl")
            if not os.path.exists(path):
                continue
            with open(path) as f:
                recs = [json.loads(line) for line in f if line.strip()]
            for r in recs:
                if r.get("episode_return") is not None:
                    steps.append(offset + r["env_steps"])
                    returns.append(r["episode_return"])
            offset += recs[-1]["env_steps"] if recs else 0
        if steps:
            curves[DISPLAY[name]] = (np.asarray(steps), np.asarray(returns))
    return curves


def _qpos_from_obs(env, clean_obs: np.ndarray) -> np.ndarray:
    """qpos (T, 14) of both free joints, rebuilt from clean observations for rendering."""
    c = env.config
    a_t = np.asarray(c.a_target)
    b_t = a_t - np.array([0.0, c.docked_offset, 0.0])
    out = np.zeros((len(clean_obs), 14))
    for t, o in enumerate(np.asarray(clean_obs, np.float64)):
        for base, q0, target in ((0, 0, a_t), (24, 7, b_t)):
            out[t, q0:q0 + 3] = o[base:base + 3] + target
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, o[base + 6:base + 15])
            out[t, q0 + 3:q0 + 7] = quat
    return out


def _table4_rows(results: dict) -> list[dict]:
    return [report.table4_row(ALGO_TYPE.get(name, "?"), DISPLAY.get(name, name), res[key], noise)
            for name, res in results.items()
            for key, noise in (("noise_off", False), ("noise_on", True))]


def stage_report_seeds(seeds: list[Seed], workdir: str, log) -> tuple[str, dict]:
    """Table 4 across the seeds, from each seed's eval.json: WORKDIR/table4.md and .csv, and
    the spread over seeds beside them (table4_seeds.png). Returns the table's path and, by
    row, the mean success over the seeds and each seed's."""
    per_seed = []
    for s in seeds:
        results = s.results
        if results is None:
            with open(os.path.join(s.workdir, "eval.json")) as f:
                results = json.load(f)
        per_seed.append(_table4_rows(results))
    rows = report.across_seeds(per_seed)
    md, _ = report.write_table4_seeds(rows, os.path.join(workdir, "table4.md"),
                                      os.path.join(workdir, "table4.csv"))
    figure = report.seed_spread(rows, os.path.join(workdir, "table4_seeds.png"))
    with open(md) as f:
        log(f.read())
    log(f"[report] Table 4 over {len(seeds)} seeds: {md}, spread {figure}")
    summary: dict[str, dict] = {}
    for r in rows:
        key = "noise_on" if r["noise"] else "noise_off"
        summary.setdefault(r["algorithm"], {})[key] = {
            "success_rate": r["success_rate"], "ci_low": r["ci_low"], "ci_high": r["ci_high"],
            "per_seed": r["success_per_seed"]}
    return md, summary


def stage_report(config, env, workdir, results: dict, policies: dict[str, str], log,
                 extras: bool = True) -> str:
    """Table 4, and with `extras` the figures, the robustness suite and the sim-to-sim check."""
    rows = _table4_rows(results)
    md, _ = report.write_table4(rows, os.path.join(workdir, "table4.md"),
                                os.path.join(workdir, "table4.csv"))
    with open(md) as f:
        log(f.read())
    if not extras:
        log("[report] figures, robustness suite and sim-to-sim check: seed 0's "
            "(--config.report.every_seed=True makes them for each seed)")
        return md
    if config.report.figures and os.path.exists(os.path.join(workdir, "figures", "fig9_alignment.png")):
        log("[report] figures found: skipped (delete WORKDIR/figures to redraw)")
    elif config.report.figures:
        for path in _figures(config, env, workdir, policies, log):
            log(f"[report] wrote {path}")
    ft = next(iter(finetune_runs(config)))  # the fine-tuned policy: the one a user takes out
    check, unflown = None, host.unmirrored(env.config)
    if unflown:
        log(f"[report] no sim-to-sim check: {unflown}")
    elif config.report.get("deploy", True) and ft in results and os.path.exists(policies.get(ft, "")):
        # The C engine's flights run on the host's cores while the suite's run on the device.
        # stage_evaluate's seed: the C engine replays the starts of MJX's noisy figure.
        pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="sim2sim")
        check = pool.submit(sim2sim.report_check, workdir, ft, policies[ft], env.config,
                            results[ft]["noise_on"], config.seed + 1000, log)
        pool.shutdown(wait=False)
    if config.report.robust_episodes > 0:
        stage_robustness(config, env, workdir, policies, log)
    if check is not None:
        check.result()
    return md


def suite_policies(config, policies: dict) -> dict:
    """The entries of `policies` (by name) that fly the robustness suite: all but the online
    baselines, unless `config.report.robust_baselines`."""
    if config.report.robust_baselines:
        return dict(policies)
    return {n: p for n, p in policies.items() if n not in config.baselines.runs}


def stage_robustness(config, env, workdir, policies: dict[str, str], log) -> str:
    """The robustness suite (`evaluate.ROBUST_SUITE`) for the expert and the policies of
    `suite_policies`, from the same starts: WORKDIR/robustness.md, .csv and .png; skipped when
    the table is there."""
    out = os.path.join(workdir, "robustness.md")
    if os.path.exists(out):
        log(f"[report] {out} found: robustness suite skipped")
        return out
    actors = {n: load_policy(p, obs_dim=env.observation_size, act_dim=env.action_size)[:2]
              for n, p in suite_policies(config, policies).items() if os.path.exists(p)}
    t0 = time.perf_counter()
    results = robustness.run(env, {"expert": evaluate.expert_spec(env, config.expert.policy)}, actors,
                             config.report.robust_episodes, seed=config.seed + 1000,
                             log=_tagged("report", log))
    n_cond = len(next(iter(results.values())))
    log(f"[report] robustness suite flown: {len(results)} policies x {n_cond} conditions x "
        f"{config.report.robust_episodes} episodes in {time.perf_counter() - t0:.1f} s, "
        "compiles included")
    paths = robustness.write(results, workdir)
    with open(paths[0]) as f:
        log(f.read())
    log(f"[report] robustness suite: {', '.join(paths)}")
    return out
