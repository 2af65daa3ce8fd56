"""The expert and offline stages' helpers."""



from dockjax.pipeline import offline


def test_summing_seconds_adds_each_calls_time(monkeypatch):
    clock = iter([10.0, 12.5, 20.0, 21.0])  # two calls: 2.5 s, then 1 s
    monkeypatch.setattr(offline.time, "perf_counter", lambda: next(clock))
    total = [0.0]
    timed = offline._summing_seconds(lambda x: [x / 2], total)
    assert timed(1) == [0.5] and timed(3) == [1.5]
    assert total == [3.5]
