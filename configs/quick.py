"""The pipeline shrunk to finish on a 2-core CPU in a few minutes (not for results)."""

from configs import pipeline


def get_config():
    c = pipeline.get_config()
    c.expert.episodes = 16
    c.expert.chunk = 16
    c.offline.algos = ("td3bc",)
    c.offline.updates = 2000
    c.offline.chunk_updates = 500
    c.offline.eval_every = 0
    for algo in ("td3bc", "iql", "bc"):
        c.offline[algo].batch_size = 256
        c.offline[algo].hidden_sizes = (64, 64)
    p = c.finetune.ppo
    p.num_envs, p.rollout_steps, p.steps_per_round = 16, 25, 400
    p.rounds, p.update_epochs = 2, 2
    c.finetune.chunk_rounds = 1
    c.finetune.warmup_ablation_rounds = 1
    b = c.baselines.ppo
    b.num_envs, b.rollout_steps, b.steps_per_round = 16, 25, 400
    b.rounds, b.update_epochs = 2, 2
    c.baselines.amp.batch_size, c.baselines.amp.updates_per_round = 64, 2
    c.baselines.runs = ("amp_curriculum",)  # the one that exercises both curriculum and AMP
    c.eval.episodes = 16
    c.report.heatmap_episodes = 4
    c.report.robust_episodes = 0  # two more evaluation compiles: minutes on a CPU
    c.report.video = False
    return c
