"""The pipeline as the paper's text gives it, where our defaults depart: Table 2's alpha = 2.5,
the plain critics (noisy inputs, raw rewards, no LayerNorm, no clipping, lambda from mean|Q|,
TD3's minimum of the twins and its target-action noise),
eq. (15)'s reward without the force cap or the success bonus, with the earlier failure
penalty of -10 (the paper gives none), and Table 3's fine-tune (no pull back to the starting
actor, critic lr 2e-6).

    python train.py --config=configs/paper.py
"""

from configs import pipeline
from dockjax.agents import critics


def get_config():
    c = pipeline.get_config()
    c.offline.td3bc.alpha = 2.5
    c.offline.td3bc.target_pessimism = 1.0  # TD3's minimum of the twins
    c.offline.td3bc.policy_noise, c.offline.td3bc.noise_clip = 0.2, 0.5
    c.offline.td3bc.lambda_scale = "q"
    for algo in ("td3bc", "iql"):
        c.offline[algo].critic = critics.paper_critic()
    c.env.force_error_cap = None
    c.env.success_bonus = 0.0
    c.env.fail_penalty = -10.0
    c.finetune.ppo.anchor_coef = 0.0
    c.finetune.ppo.critic_lr = c.finetune.ppo.actor_lr  # Table 3's one lr, 2e-6
    return c
