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
