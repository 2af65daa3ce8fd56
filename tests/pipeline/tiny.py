"""The pipeline tests' config and seeds."""

from configs import quick
from dockjax.pipeline import layout


def tiny():
    """The quick config shrunk so that a whole run takes seconds on a CPU."""
    c = quick.get_config()
    c.env.max_steps = 300  # episodes time out early: this tests the plumbing, not docking
    c.expert.episodes = 3
    c.expert.chunk = 2  # two chunks, the last one padded
    c.offline.updates = 60
    c.offline.chunk_updates = 30
    c.offline.td3bc.batch_size = 64
    p = c.finetune.ppo
    # Two rounds, one per chunk: a kill between them resumes from a checkpoint.
    p.num_envs, p.rollout_steps, p.steps_per_round, p.rounds, p.update_epochs = 4, 10, 40, 2, 1
    c.finetune.chunk_rounds = 1
    p.actor_hidden_sizes = tuple(c.offline.td3bc.hidden_sizes)
    c.finetune.warmup_ablation_rounds = 0  # test_finetune_warmup_ablation covers it
    # PPO from scratch with the fine-tune's exact config and env: the same jitted program, so
    # the stage is covered without another compile (test_baselines_side_by_side_wiring covers the
    # rest).
    c.baselines.ppo = p.copy_and_resolve_references()
    c.baselines.runs = ("ppo_scratch",)
    # 2 x 5 evaluation episodes, and the robustness suite's 10 conditions x 1: one batch, so the
    # suite reuses the evaluate stage's compiled programs.
    c.eval.episodes = 5
    c.report.robust_episodes = 1
    c.report.robust_baselines = True  # the suite's policies as the evaluate stage's: one program
    c.report.heatmap_episodes = 2
    c.report.box_scales, c.report.noise_scales = (0.5, 1.0), (0.0, 1.0)
    return c


def seed_at(config, workdir, dataset="", policies=None, index=0):
    return layout.Seed(index, config, str(workdir), dataset=str(dataset), policies=policies or {})
