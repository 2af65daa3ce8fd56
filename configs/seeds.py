"""The paper-scale pipeline at 5 training seeds: every Table 4 row trained 5 times (seed,
seed + 1, ..., each in WORKDIR/seed_I/), reported as the mean over the seeds with a Student-t
95 % interval and each seed's 1000-episode figures (WORKDIR/table4.md, table4_seeds.png).

    python train.py --config=configs/seeds.py
"""

from configs import pipeline


def get_config():
    c = pipeline.get_config()
    c.seeds = 5
    return c
