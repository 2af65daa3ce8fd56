"""The paper-scale pipeline under randomized dynamics: every reset of the expert's data, the
offline learners' progress evaluations, the fine-tune and the baselines draws an airframe from
the ranges of `env.randomization` (mass, centre of mass, motor gain and lag, latency, sensor
noise, wind, gusts, A's drifting station). Table 4 is still flown in the nominal env; the
robustness suite (`python -m dockjax.evaluate --suite=robust`) tells the policies apart.
Every stage's controller has a hover-thrust estimator and a mixer that gives up yaw before
attitude (docs/STUDIES.md, "The controller's thrust-scale estimator", "The mixer under contact
torques"), so the suite here is flown with them too. `--config.finetune.ppo.critic_privileged=True`
also shows the fine-tune's critic the true dynamics of each env (its actor never sees them).

    python train.py --config=configs/robust.py
"""

from configs import pipeline


def get_config():
    c = pipeline.get_config()
    r = c.env.randomization
    r.enabled = True
    # [D] Narrower than the env's default ranges where the expert is most sensitive: under
    # every default range it docked 0.8-1.6 % of 128 noisy episodes (CPU), with +-1 cm of
    # centre-of-mass offset alone 6 %, rotor gains of +-10 % alone 7 %, +-15 % of mass alone
    # 17-24 %. With these three narrowed and the other ranges at their defaults it docked
    # 29.7 % [22.4, 38.1], a share like the paper's expert's 40 %, so the expert data holds
    # dockings to learn from (docs/STUDIES.md, "The expert under randomized dynamics").
    r.mass_a = r.mass_b = (0.97, 1.03)
    r.com_offset = (-0.002, 0.002)
    r.motor_gain = (0.98, 1.02)
    # [D] Gusts up to the suite's 2 m/s, so training meets the strongest gusts it is judged in
    # (the env's default range stops at 0.5 m/s; docs/STUDIES.md, "Gusts over the pair").
    r.gust_std = (0.0, 2.0)
    # [D] The controller options: without the estimator no policy docks a B 20 % heavier (the
    # paper's controller has no integral action on thrust); without the mixer, contact torques
    # saturate the rotors and tip A over.
    c.env.thrust_estimation_rate = 20.0
    c.env.mixer = "yaw_last"
    return c
