"""What the evaluate stage and the report fly."""



from configs import quick
from dockjax.pipeline import assess


def test_robustness_suite_leaves_the_online_baselines_out_unless_asked():
    c = quick.get_config()
    names = {n: n + ".npz" for n in (*c.offline.algos, "td3bc_ppo", *c.baselines.runs)}
    assert set(assess.suite_policies(c, names)) == {*c.offline.algos, "td3bc_ppo"}
    c.report.robust_baselines = True
    assert assess.suite_policies(c, names) == names
