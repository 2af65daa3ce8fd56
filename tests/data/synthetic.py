"""Synthetic expert trajectories for the data layer's tests (and the tests that write a
dataset of their own)."""

import time

import numpy as np

from dockjax.rollout import REWARD_TERMS, Trajectory

T, B, OBS, ACT = 12, 5, 42, 8
# (length, terminated, truncated) at the last valid step. Env 0 is still running when the
# buffer ends: the writer stores it as truncated there.
EPISODES = [(12, 0, 0), (5, 1, 0), (8, 0, 1), (1, 1, 0), (12, 1, 0)]
SEEDS = np.array([101, 7, 3_000_000_123, 0, 42], np.int64)
DATASET_ID = "dockjax/test-expert-v0"


def make_traj(rng, episodes=EPISODES, num_t=T):
    """A numpy `Trajectory` whose next_obs[t] == obs[t+1] inside episodes, garbage after them."""
    batch = len(episodes)
    seq = rng.normal(size=(num_t + 1, batch, OBS)).astype(np.float32)
    clean_seq = rng.normal(size=(num_t + 1, batch, OBS)).astype(np.float32)
    lengths = np.array([e[0] for e in episodes])
    valid = np.arange(num_t)[:, None] < lengths[None]
    obs, nxt = seq[:-1].copy(), seq[1:].copy()
    cobs, cnxt = clean_seq[:-1].copy(), clean_seq[1:].copy()
    for a in (obs, nxt, cobs, cnxt):  # frozen-state padding must never reach the file
        a[~valid] = rng.normal(size=(int((~valid).sum()), OBS))
    terminated = np.zeros((num_t, batch), np.float32)
    truncated = np.zeros((num_t, batch), np.float32)
    for i, (length, term, trunc) in enumerate(episodes):
        terminated[length - 1, i] = term
        truncated[length - 1, i] = trunc
    f32 = lambda *s: rng.normal(size=s).astype(np.float32)
    return Trajectory(
        obs=obs,
        clean_obs=cobs,
        action=f32(num_t, batch, ACT),
        reward=f32(num_t, batch),
        terms={t: f32(num_t, batch) for t in REWARD_TERMS},
        next_obs=nxt,
        next_clean_obs=cnxt,
        terminated=terminated,
        truncated=truncated,
        success=(rng.random((num_t, batch)) < 0.3).astype(np.float32),
        failure=rng.integers(0, 4, (num_t, batch)).astype(np.int32),
        depth=f32(num_t, batch),
        lateral=f32(num_t, batch),
        contact_wrench=f32(num_t, batch, 6),
        valid=valid,
    )


def expected_truncations(episodes=EPISODES, num_t=T):
    out = []
    for length, term, trunc in episodes:
        tr = np.zeros(length, bool)
        tr[-1] = bool(trunc) or (length == num_t and not term)
        out.append(tr)
    return out



def until(condition, what: str, seconds: float = 60.0) -> None:
    """Return once `condition()` holds (a guard against hanging, not a timing)."""
    deadline = time.monotonic() + seconds
    while not condition():
        assert time.monotonic() < deadline, f"never {what}"
        time.sleep(0.002)


