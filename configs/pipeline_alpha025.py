"""The paper-scale pipeline with TD3BC's alpha at 0.25 instead of Table 2's 2.5.

Why a second config: with the eq. (16) rewards, Q of the data sits near zero (IQL's in-sample
Q drifts toward zero too, so this is the reward, not only the actor leaving the data). TD3BC's
weight lambda = alpha / mean|Q| then grows to tens, the Q term drowns the BC term, and the
actor leaves the data: at alpha 2.5 it docked in 12 % of noisy episodes in our CPU run, at
0.25 in 96.9 % of 1000 (README, Results). Table 2's value stays the default of
configs/pipeline.py, as SPEC.md asks of a [P] value; this file is the departure beside it.

    python train.py --config=configs/pipeline_alpha025.py
"""

from configs import pipeline


def get_config():
    c = pipeline.get_config()
    c.offline.td3bc.alpha = 0.25
    return c
