"""The host side of every learner: the resumable chunk loop (`loop.run_chunks`), checkpoints
(`checkpoint`), metrics.jsonl and TensorBoard (`records`), and what a learner's config is to
`jit` (`config`: frozen configs, the matmul precision)."""
