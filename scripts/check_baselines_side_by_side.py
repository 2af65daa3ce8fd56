"""The baselines stage side by side (`baselines.group_runs`) against one run after another,
with the real DockingEnv at tiny sizes: the exported policies must agree to float order.

Too slow for the suite (about 5 min on 2 cores, mostly compilation); the suite checks the
parts (tests/sim/test_curriculum.py, tests/agents/test_ppo.py and test_amp.py, the wiring in
tests/test_pipeline.py). On 2026-12-14 (2 cores) the largest difference was 1.5e-8.

    python scripts/check_baselines_side_by_side.py
"""

import os
import shutil
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from dockjax import pipeline  # noqa: E402
from dockjax.agents import policy_io  # noqa: E402
from dockjax.sim import DockingEnv  # noqa: E402
from tests.test_pipeline import _tiny  # noqa: E402


def main(root: str = "/tmp/check_baselines") -> None:
    t0 = time.time()
    shutil.rmtree(root, ignore_errors=True)
    c = _tiny()
    c.stages = "expert"
    pipeline.run(c, os.path.join(root, "ds"), log=lambda m: None)
    ds = pipeline.dataset_path(c, os.path.join(root, "ds"))
    print(f"expert data: {time.time() - t0:.0f} s", flush=True)
    c.baselines.runs = pipeline.BASELINES
    c.baselines.ppo.rounds = 2  # one round of pre-dock flight, one of docking
    c.baselines.amp.batch_size, c.baselines.amp.updates_per_round = 32, 1
    c.baselines.amp_max_transitions = 200
    actors = {}
    for grouped in (True, False):
        c.baselines.group_runs = grouped
        workdir = os.path.join(root, "side_by_side" if grouped else "one_by_one")
        os.makedirs(os.path.join(workdir, "policies"))
        t1 = time.time()
        pipeline.stage_baselines(c, DockingEnv(c.env), workdir, ds, log=lambda m: None)
        actors[grouped] = {n: policy_io.load_policy(os.path.join(workdir, "policies", f"{n}.npz"),
                                                    obs_dim=42, act_dim=8)[0] for n in pipeline.BASELINES}
        print(f"{'side by side' if grouped else 'one by one'}: {time.time() - t1:.0f} s", flush=True)
    for n in pipeline.BASELINES:
        diff = max(float(np.abs(x - y).max()) for x, y in
                   zip(jax.tree.leaves(actors[True][n]), jax.tree.leaves(actors[False][n]), strict=True))
        print(f"{n}: largest actor difference {diff:.2e}")
        assert diff < 1e-4, n


if __name__ == "__main__":
    main()
