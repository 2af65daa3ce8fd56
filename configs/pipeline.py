"""The main job at paper scale: expert data -> offline learners -> evaluation -> report.
Every number of SPEC.md is a field below (the env's in `env`, the expert's in `expert`)."""

import ml_collections

from dockjax import expert
from dockjax.agents import amp, bc, iql, ppo, td3bc
from dockjax.sim.config import default_config as env_config


def get_config():
    c = ml_collections.ConfigDict()
    c.stages = "expert,offline,finetune,baselines,evaluate,report"
    c.seed = 0
    # [D] Training seeds of every Table 4 row: seed I runs with seed + I in WORKDIR/seed_I/ and
    # the report adds the table across them (configs/seeds.py); 1: one run, in WORKDIR itself.
    c.seeds = 1
    c.env = env_config()

    c.expert = ml_collections.ConfigDict()
    c.expert.policy = expert.default_config()
    c.expert.episodes = 5000  # [P §4.2]
    c.expert.chunk = 1000  # episodes rolled out per jitted call
    c.expert.noise = True  # [D] collect with sensor noise, as the learners will be evaluated
    c.expert.dataset_dir = ""  # empty: WORKDIR/dataset (5000 episodes: about 1.5 GB)

    c.offline = ml_collections.ConfigDict()
    c.offline.algos = ("td3bc", "iql", "bc")  # BC: the row the other two must beat
    c.offline.td3bc = td3bc.default_config()  # Table 2, but for alpha below
    # [D] alpha 0.25, not Table 2's 2.5: with today's critics (calibrated, bounded) 20 k updates
    # on 64 noisy expert episodes docked 35.9 % [25.3, 48.2] of 64 noisy episodes at 2.5 and
    # 96.9 % [89.3, 99.1] at 0.25 (docs/STUDIES.md, "TD3BC's alpha"). Table 2's value is
    # configs/paper.py's, or --config.offline.td3bc.alpha=2.5.
    c.offline.td3bc.alpha = 0.25
    # [D] Targets of half the twins' minimum, half their mean, and target-action noise of 0.05
    # (clip 0.125), not TD3's minimum and 0.2 (0.5) of Table 2 (configs/paper.py): on an H100,
    # 1 M updates with the minimum left TD3BC's mean Q 1.38 mean |returns| below the data's
    # return and falling. On a 2-core CPU (64 noisy expert episodes, batch 256, 256-256 critics,
    # 60 k updates) the calibration was -0.76 with Table 2's values, -0.47 with the smaller noise
    # alone, -0.40 with the half-mean alone and -0.04 with both (IQL's -0.05 on the same data),
    # each actor 90-95 % of 64 noisy episodes (docs/STUDIES.md, "TD3BC's target"); run on to
    # 150 k, it levelled at +0.2.
    c.offline.td3bc.target_pessimism = 0.5
    c.offline.td3bc.policy_noise = 0.05
    c.offline.td3bc.noise_clip = 0.125
    c.offline.iql = iql.default_config()
    c.offline.bc = bc.default_config()
    # [D] Updates of each offline learner (the paper gives none; TD3+BC's own runs take 1 M).
    # In 1 M updates on an H100 (commit ab41d22) nothing measured was better after 250 k: TD3BC
    # docked 94.1 % of 256 noisy episodes at 250 k and 95.3 % at 1 M, IQL 98.1 and 97.3 %, BC
    # 96.5 and 89.8 %; TD3BC's critic was best calibrated at 250 k (-0.02 of the data's return,
    # -0.18 at 1 M), IQL's within 0.04 from 100 k on (docs/STUDIES.md, "The offline learners at
    # paper scale"). 250 k take 86 + 48 + 23 s of updates at the profiled rates, where 1 M took
    # 630 of the pipeline's 1390 s (BENCHMARKS.md, "The whole pipeline").
    c.offline.updates = 250_000
    c.offline.chunk_updates = 10_000
    # Chunks between evaluations during training (0: none). [D] 10: at 100 k, 200 k and the
    # end, three success rates per learner; ten evaluations took 130 s of the H100's offline
    # stage.
    c.offline.eval_every = 10
    c.offline.eval_episodes = 256

    c.finetune = ml_collections.ConfigDict()
    c.finetune.init_from = "td3bc"  # [P]
    c.finetune.ppo = ppo.default_config()  # Table 3: 842 rounds of 40 000 steps
    # [D] A pull back to the starting actor (anchor_coef) and a critic that fits 50x faster
    # than Table 3's lr 2e-6 (configs/paper.py keeps Table 3's). On an H100, seeds 0, 1 and 4
    # from a 1 M-update TD3BC actor (95.6 % of 1000 noisy episodes in 948 steps): Table 3's
    # ended at 89.1, 49.6 and 4.9 %; with these two, 98.8-99.0 % in 804-830 steps, every 100
    # rounds at 97.5 % or more; from this config's 250 k-update actor, 98.4 % in 776 (H200).
    # Anchors of 0.1 and more kept the actor near its start (94-98 % in 898-956 steps); 0.006
    # (on an H200) ended at 97.3-98.1 % in 785-798 steps and 0.003 at 95.5-95.8 % in 749-771:
    # a smaller anchor trades success for speed.
    # docs/STUDIES.md, "The fine-tune's anchor to its starting actor".
    c.finetune.ppo.anchor_coef = 0.01
    c.finetune.ppo.critic_lr = 1e-4
    # [D] Rounds per jitted chunk between progress lines and checkpoints (also the baselines'):
    # 50 is what the GPU timings in BENCHMARKS.md ran with, about 8 s a chunk on an H100/H200.
    c.finetune.chunk_rounds = 50
    c.finetune.noise = True  # [P §4.3] fine-tune with sensor noise on
    # [SPEC §8] the ablation: the same run again with this many critic-only rounds first (0: off)
    c.finetune.warmup_ablation_rounds = 20

    # Online baselines of Table 4 [P §4.1], each with the fine-tune run's step budget.
    c.baselines = ml_collections.ConfigDict()
    c.baselines.runs = ("ppo_scratch", "ppo_curriculum", "amp_curriculum")
    c.baselines.noise = True
    c.baselines.ppo = ppo.default_config()
    # [D] Table 3 is a fine-tune's (lr 2e-6, clip 0.05); from scratch, the usual PPO values.
    c.baselines.ppo.actor_lr = 3e-4
    c.baselines.ppo.critic_lr = 3e-4
    c.baselines.ppo.clip_eps = 0.2
    c.baselines.ppo.init_log_std = -0.5
    c.baselines.ppo.rounds = c.finetune.ppo.get_ref("rounds")  # the same budget, one flag to set
    c.baselines.predock_fraction = 0.5  # [D] share of the rounds spent in stage 1 (pre-dock)
    c.baselines.amp = amp.default_config()
    c.baselines.amp_max_transitions = 2_000_000  # [D] expert pairs kept for the discriminator

    c.eval = ml_collections.ConfigDict()
    c.eval.episodes = 1000  # [P: 200; SPEC §9: >= 1000]
    c.eval.noise_during_training = True

    c.report = ml_collections.ConfigDict()
    c.report.figures = True  # Figs. 6-9, the robustness heat-map
    c.report.video = True  # an MP4/GIF of one docking (needs EGL or OSMesa; skipped without)
    c.report.box_scales = (0.5, 1.0, 1.5)
    c.report.noise_scales = (0.0, 1.0, 2.0)
    c.report.heatmap_episodes = 200  # per cell
    # The robustness suite (evaluate.ROBUST_SUITE), episodes per condition and policy; 0: off.
    c.report.robust_episodes = 1000
    # [D] The online baselines (PPO from scratch, the curricula, AMP), which dock 0-4 % of nominal
    # episodes, are left out of the suite: a third of its flights, about 19 s of an H200's 56 s.
    # True: they fly it too.
    c.report.robust_baselines = False
    # [D] With several seeds, the figures, the robustness suite and the sim-to-sim check are
    # made for seed 0 alone (Table 4 across seeds is what compares the methods, and these cost
    # minutes a seed); True: for every seed.
    c.report.every_seed = False
    return c
