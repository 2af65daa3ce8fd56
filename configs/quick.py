"""The pipeline shrunk to finish on a 2-core CPU in a few minutes (not for results)."""

from configs import pipeline


def get_config():
    c = pipeline.get_config()
    c.expert.episodes = 16
    c.expert.chunk = 16
    c.offline.algos = ("td3bc",)
    c.offline.updates = 2000
    c.offline.chunk_updates = 500
    c.offline.eval_every = 0
    for algo in ("td3bc", "iql", "bc"):
        c.offline[algo].batch_size = 256
        c.offline[algo].hidden_sizes = (64, 64)
    c.eval.episodes = 16
    return c
