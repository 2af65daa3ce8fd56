"""The paper-scale pipeline with TD3BC's alpha at 0.25 instead of Table 2's 2.5.

The README's earlier paper-scale results were trained with this alpha and the plain critics
(`dockjax.agents.critics.paper_critic()`): there, lambda = alpha / mean|Q| followed an
untrained critic's error to tens, and at alpha 2.5 the actor left the data (12 % of noisy
episodes docked in a CPU run). With today's critic defaults (clean inputs, reward scale,
LayerNorm, clipped targets, lambda from the data's returns) Table 2's alpha stays on the data in
the CPU runs of the README; this file keeps the smaller alpha reachable beside it.

    python train.py --config=configs/pipeline_alpha025.py
"""

from configs import pipeline


def get_config():
    c = pipeline.get_config()
    c.offline.td3bc.alpha = 0.25
    return c
