"""The pipeline as the paper's text gives it, where our defaults depart: Table 2's alpha = 2.5,
the plain critics (noisy inputs, raw rewards, no LayerNorm, no clipping, lambda from mean|Q|),
and eq. (15)'s reward without the force cap or the success bonus, with the earlier failure
penalty of -10 (the paper gives none).

    python train.py --config=configs/paper.py
"""

from configs import pipeline
from dockjax.agents import critics


def get_config():
    c = pipeline.get_config()
    c.offline.td3bc.alpha = 2.5
    c.offline.td3bc.lambda_scale = "q"
    for algo in ("td3bc", "iql"):
        c.offline[algo].critic = critics.paper_critic()
    c.env.force_error_cap = None
    c.env.success_bonus = 0.0
    c.env.fail_penalty = -10.0
    return c
