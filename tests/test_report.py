"""Report figures and Table 4 from synthetic trajectories: no env, no MJX."""

import csv

import numpy as np
import pytest
from PIL import Image

from dockjax import report
from dockjax.rollout import REWARD_TERMS, Trajectory

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
T, B, LENGTHS = 400, 3, (400, 250, 1)


def _trajectory(seed=0):
    """An approach along +y that slides into the barrel and presses with about 1 N; steps
    past each episode's end hold NaN so that plotting them would show."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] * np.ones((1, B))
    clean = np.zeros((T, B, 42), np.float32)
    clean[..., 25] = -0.6 * np.exp(-t / 120.0)  # B's y error closes
    clean[..., 28] = 0.6 / 120.0 / report.DT * np.exp(-t / 120.0)
    clean[..., 6] = clean[..., 10] = clean[..., 14] = 1.0
    obs = clean + rng.normal(0.0, 0.01, clean.shape).astype(np.float32)
    depth = (0.14 * (1 - np.exp(-t / 80.0)) - 0.05).astype(np.float32)
    lateral = (0.05 * np.exp(-t / 60.0)).astype(np.float32)
    wrench = np.zeros((T, B, 6), np.float32)
    wrench[..., 1] = np.where(depth > 0, 1.0 + 0.2 * np.sin(t / 10.0), 0.0)
    valid = np.arange(T)[:, None] < np.asarray(LENGTHS)[None, :]
    nan = lambda x: np.where(valid.reshape(valid.shape + (1,) * (x.ndim - 2)), x, np.nan)
    zeros = np.zeros((T, B), np.float32)
    return Trajectory(
        obs=nan(obs), clean_obs=nan(clean), action=np.zeros((T, B, 8), np.float32),
        reward=zeros, terms={k: zeros for k in REWARD_TERMS}, next_obs=obs, next_clean_obs=clean,
        terminated=zeros, truncated=zeros, success=zeros, failure=zeros.astype(np.int32),
        depth=nan(depth), lateral=nan(lateral), contact_wrench=nan(wrench), valid=valid,
    )


def _assert_png(path):
    with open(path, "rb") as f:
        assert f.read(8) == PNG_MAGIC
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size[0] > 100 and im.size[1] > 100
        im.verify()


@pytest.fixture(scope="module")
def traj():
    return _trajectory()


def test_episode_steps_are_the_valid_prefix(traj):
    np.testing.assert_array_equal(report._episode(traj, 1), np.arange(250))
    assert report._episode(traj, 2).tolist() == [0]
    with pytest.raises(ValueError, match="out of range"):
        report._episode(traj, B)
    empty = traj.replace(valid=np.zeros((T, B), bool))
    with pytest.raises(ValueError, match="no valid steps"):
        report._episode(empty, 0)


@pytest.mark.parametrize("episode", [0, 1, 2])
def test_episode_figures(traj, tmp_path, episode):
    paths = [
        report.fig7_noise(traj, episode, tmp_path / f"f7_{episode}.png"),
        report.fig8_force(traj, episode, tmp_path / f"f8_{episode}.png", f_target=1.0),
        report.fig9_alignment(traj, episode, tmp_path / "sub" / f"f9_{episode}.png",
                              success_depth=0.115, success_lateral=0.02),
    ]
    for p in paths:
        _assert_png(p)


def test_fig7_accepts_one_body(traj, tmp_path):
    _assert_png(report.fig7_noise(traj, 0, tmp_path / "f7b.png", bodies=("B",)))


def test_training_figures(tmp_path):
    steps = np.linspace(0, 1e6, 50)
    curves = {"PPO": (steps, np.log1p(steps)), "PPO CL": (steps, np.random.default_rng(0).normal(
        size=(3, 50)).cumsum(1))}
    _assert_png(report.fig5_curves(curves, tmp_path / "f5.png"))
    _assert_png(report.fig6_finetune(steps, np.sqrt(steps), np.exp(-steps / 5e5), tmp_path / "f6.png"))


def test_heatmap(tmp_path):
    grid = np.array([[0.9, 0.7, 0.4], [0.8, 0.5, np.nan]])
    _assert_png(report.robustness_heatmap(grid, [1.0, 1.5, 2.0], ["off", "on"], tmp_path / "h.png"))
    with pytest.raises(ValueError, match="grid shape"):
        report.robustness_heatmap(grid.T, [1.0, 1.5, 2.0], ["off", "on"], tmp_path / "bad.png")


def test_table4(tmp_path):
    summary = {"success_rate": 0.512, "ci_low": 0.48, "ci_high": 0.54, "mean_steps": 1012.4}
    rows = [report.table4_row("Expert", "Expert", summary, noise=False)]
    rows += [{"type": "Offline", "algorithm": a, "success_rate": 0.7, "ci_low": 0.67, "ci_high": 0.73,
              "mean_steps": 950.0, "noise": True} for a in ("TD3BC", "IQL")]
    rows += [{"type": "Offline-to-online", "algorithm": "TD3BC + PPO", "success_rate": 0.9,
              "ci_low": 0.88, "ci_high": 0.92, "mean_steps": 900.0, "noise": 1.0}]
    rows += [{"type": "Online", "algorithm": a, "success_rate": 0.0, "ci_low": 0.0, "ci_high": 0.004,
              "mean_steps": None, "noise": False} for a in ("PPO", "PPO CL", "AMP CL")]
    md, csv_path = report.write_table4(rows, tmp_path / "t4.md", tmp_path / "t4.csv")

    text = open(md).read()
    lines = text.strip().splitlines()
    assert "Paper success" in lines[0] and "Paper steps" in lines[0]
    assert len(lines) == 2 + len(rows)
    by_alg = {line.split("|")[2].strip(): [c.strip() for c in line.split("|")[1:-1]] for line in lines[2:]}
    assert by_alg["Expert"][3:] == ["51%", "[48%, 54%]", "1012", "40%", "-"]
    assert by_alg["TD3BC"][-2:] == ["65%", "980"]
    assert by_alg["IQL"][-2:] == ["60%", "990"]
    assert by_alg["TD3BC + PPO"][-2:] == ["95%", "890"]
    for a in ("PPO", "PPO CL", "AMP CL"):
        assert by_alg[a][5] == "-" and by_alg[a][-2:] == ["x", "x"]

    with open(csv_path, newline="") as f:
        table = list(csv.DictReader(f))
    assert [r["algorithm"] for r in table] == [r["algorithm"] for r in rows]
    assert set(report.TABLE4_COLUMNS) == set(table[0])
    assert float(table[1]["paper_success"]) == 0.65 and table[1]["paper_steps"] == "980"
    assert table[0]["paper_steps"] == "" and table[0]["noise"] == "false"
    assert table[4]["paper_success"] == "x" and table[4]["mean_steps"] == ""


def test_table4_keeps_given_paper_numbers(tmp_path):
    rows = [{"type": "Offline", "algorithm": "BC", "success_rate": 0.3, "ci_low": 0.2, "ci_high": 0.4,
             "mean_steps": 1100, "noise": False, "paper_success": 0.5, "paper_steps": 1000}]
    md, _ = report.write_table4(rows, tmp_path / "t.md", tmp_path / "t.csv")
    assert "| 50% | 1000 |" in open(md).read()
    assert report.paper_numbers("td3bc+ppo") == (0.95, 890)
    assert report.paper_numbers("unknown") == (None, None)


def test_t_interval_by_hand_and_scipy():
    from scipy import stats

    # n = 5: mean 0.9, sample std 0.1 (ddof 1), t_{0.975, 4} = 2.7764451051977987 (tables).
    mean, low, high = report.t_interval([0.8, 0.85, 0.9, 0.95, 1.0], 0.95)
    s = np.std([0.8, 0.85, 0.9, 0.95, 1.0], ddof=1)
    assert mean == pytest.approx(0.9)
    assert high - mean == pytest.approx(2.7764451051977987 * s / np.sqrt(5), rel=1e-12)
    assert mean - low == pytest.approx(high - mean, rel=1e-12)
    # Against scipy's own interval, at another confidence, with None and NaN left out.
    x = [1012.0, 987.5, None, 1101.25, float("nan")]
    want = stats.t.interval(0.9, 2, loc=np.mean([1012.0, 987.5, 1101.25]),
                            scale=stats.sem([1012.0, 987.5, 1101.25]))
    got = report.t_interval(x, 0.9)
    assert got[1:] == pytest.approx(want, rel=1e-12)
    assert report.t_interval([0.7]) == (0.7, None, None)  # one seed: no interval
    assert report.t_interval([None, float("nan")]) == (None, None, None)


def _seed_rows(success, steps):
    """One seed's Table 4 rows: the expert and TD3BC, noise off and on."""
    out = []
    for (algo, type_), (s_off, s_on), (m_off, m_on) in zip(
            (("Expert", "rule-based"), ("TD3BC", "offline")), success, steps, strict=True):
        for noise, s, m in ((False, s_off, m_off), (True, s_on, m_on)):
            out.append(report.table4_row(type_, algo, {"success_rate": s, "ci_low": 0.0,
                                                       "ci_high": 1.0, "mean_steps": m}, noise))
    return out


def test_across_seeds_means_intervals_and_per_seed_values():
    per_seed = [_seed_rows(((0.90, 0.80), (0.97, 0.95)), ((1000.0, 1010.0), (950.0, None))),
                _seed_rows(((0.92, 0.84), (0.99, 0.91)), ((990.0, 1030.0), (930.0, 940.0))),
                _seed_rows(((0.94, 0.82), (1.00, 1.00)), ((980.0, 1020.0), (910.0, 960.0)))]
    rows = report.across_seeds(per_seed)
    assert [(r["algorithm"], r["noise"]) for r in rows] == [
        ("Expert", False), ("Expert", True), ("TD3BC", False), ("TD3BC", True)]
    expert_off = rows[0]
    # mean 0.92, sample std 0.02, t_{0.975, 2} = 4.302652729749464: half-width 0.0496828
    assert expert_off["seeds"] == 3 and expert_off["success_per_seed"] == [0.90, 0.92, 0.94]
    assert expert_off["success_rate"] == pytest.approx(0.92)
    assert expert_off["ci_high"] - 0.92 == pytest.approx(4.302652729749464 * 0.02 / np.sqrt(3))
    assert expert_off["mean_steps"] == pytest.approx(990.0)
    assert expert_off["steps_ci_low"] == pytest.approx(990.0 - 4.302652729749464 * 10 / np.sqrt(3))
    assert expert_off["paper_success"] == 0.40 and expert_off["type"] == "rule-based"
    td3bc_off = rows[2]  # 0.97, 0.99, 1.00: the interval passes 100 %, a rate does not
    assert td3bc_off["ci_high"] == 1.0 and td3bc_off["ci_low"] < td3bc_off["success_rate"]
    td3bc_on = rows[3]  # seed 0 never docked: its steps are left out of the steps' mean
    assert td3bc_on["steps_per_seed"] == [None, 940.0, 960.0]
    assert td3bc_on["mean_steps"] == pytest.approx(950.0)
    # A row that one seed lacks counts the seeds that have it; one seed gives no interval.
    rows = report.across_seeds([per_seed[0], per_seed[1][:2]])
    assert rows[2]["seeds"] == 1 and rows[2]["success_per_seed"] == [0.97, None]
    assert rows[2]["success_rate"] == 0.97 and rows[2]["ci_low"] is None


def test_table4_seeds_markdown_csv_and_spread(tmp_path):
    per_seed = [_seed_rows(((0.90, 0.80), (0.97, 0.0)), ((1000.0, 1010.0), (950.0, None))),
                _seed_rows(((0.92, 0.84), (0.99, 0.0)), ((990.0, 1030.0), (930.0, None)))]
    rows = report.across_seeds(per_seed)
    md, csv_path = report.write_table4_seeds(rows, tmp_path / "t4.md", tmp_path / "t4.csv")
    lines = open(md).read().strip().splitlines()
    assert "Success, mean of 2 seeds" in lines[0] and len(lines) == 2 + len(rows)
    cells = [c.strip() for c in lines[2].split("|")[1:-1]]
    assert cells[:5] == ["rule-based", "Expert", "off", "91.0%",
                         f"[{100 * rows[0]['ci_low']:.1f}%, {100 * rows[0]['ci_high']:.1f}%]"]
    assert cells[5] == "995" and cells[7:] == ["90.0%, 92.0%", "1000, 990", "40%", "-"]
    never = [c.strip() for c in lines[5].split("|")[1:-1]]  # TD3BC, noise on: never docked
    assert never[3:9] == ["0.0%", "[0.0%, 0.0%]", "-", "-", "0.0%, 0.0%", "-, -"]
    with open(csv_path, newline="") as f:
        table = list(csv.DictReader(f))
    assert set(table[0]) == set(report.SEEDS_COLUMNS)
    assert table[0]["success_per_seed"] == "0.9;0.92" and table[3]["steps_per_seed"] == ";"
    assert table[3]["mean_steps"] == "" and float(table[0]["mean_steps"]) == 995.0
    _assert_png(report.seed_spread(rows, tmp_path / "spread.png"))
    one = report.across_seeds(per_seed[:1])  # one seed: dots and means, no intervals
    _assert_png(report.seed_spread(one, tmp_path / "one.png"))
