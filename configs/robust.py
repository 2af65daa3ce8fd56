"""The paper-scale pipeline under randomized dynamics: every reset of the expert's data, the
offline learners' progress evaluations, the fine-tune and the baselines draws an airframe from
the ranges of `env.randomization` (mass, centre of mass, motor gain and lag, latency, sensor
noise, wind, gusts, A's drifting station). Table 4 is still flown in the nominal env; the
robustness suite (`python -m dockjax.evaluate --suite=robust`) tells the policies apart.
`--config.finetune.ppo.critic_privileged=True` also shows the fine-tune's critic the true
dynamics of each env (its actor never sees them).

    python train.py --config=configs/robust.py
"""

from configs import pipeline


def get_config():
    c = pipeline.get_config()
    c.env.randomization.enabled = True
    return c
