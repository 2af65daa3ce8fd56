"""Offscreen frames of the docking model from qpos alone (mj_forward on CPU, no MJX steps)."""

import numpy as np
import pytest

from dockjax import render

W, H = 160, 120


@pytest.fixture(scope="module")
def env():
    try:
        render.gl_backend()
    except render.RenderUnavailable as e:
        pytest.skip(f"no offscreen GL here ({e}); CI: apt-get install -y libegl1 libosmesa6")
    from dockjax.sim import DockingEnv

    return DockingEnv()


def _qpos(env, b_shift=(0.0, 0.0, 0.0), n=1):
    q = np.tile(np.asarray(env.mj_model.qpos0, np.float64), (n, 1))
    q[:, 7:10] += b_shift
    return q


def test_frames_shape_and_content(env):
    images = render.frames(env, _qpos(env, n=3), width=W, height=H)
    assert images.shape == (3, H, W, 3) and images.dtype == np.uint8
    assert images[0].astype(float).var() > 0.0
    np.testing.assert_array_equal(images[0], images[2])  # same pose, same picture


def test_moving_b_changes_the_image(env):
    q = np.concatenate([_qpos(env), _qpos(env, (0.0, 0.4, 0.1)), _qpos(env, (0.1, 0.0, -0.2))])
    images = render.frames(env, q, width=W, height=H).astype(int)
    assert np.abs(images[1] - images[0]).mean() > 0.5
    assert np.abs(images[2] - images[0]).mean() > 0.5


def test_stride_and_bad_input(env):
    assert render.frames(env, _qpos(env, n=5), width=W, height=H, stride=2).shape[0] == 3
    with pytest.raises(ValueError, match="qpos_seq"):
        render.frames(env, np.zeros((2, 7)), width=W, height=H)


def test_render_episode_writes_a_video(env, tmp_path):
    q = _qpos(env, n=12)
    q[:, 8] += np.linspace(0.0, 0.5, 12)
    path = render.render_episode(env, q, tmp_path / "ep.mp4", fps=10, width=W, height=H, stride=3)
    assert path.endswith((".mp4", ".gif"))
    data = open(path, "rb").read()
    assert len(data) > 1000
    assert data[:6] in (b"GIF89a", b"GIF87a") or data[4:8] == b"ftyp"


def test_large_frames_do_not_touch_the_env_model(env):
    off = env.mj_model.vis.global_.offwidth
    sized = render._sized_model(env.mj_model, off + 64, 32)
    assert sized.vis.global_.offwidth == off + 64 and env.mj_model.vis.global_.offwidth == off


def test_no_gl_raises_render_unavailable(monkeypatch):
    monkeypatch.setattr(render, "_candidates", lambda: ("nonexistent",))
    render.gl_backend.cache_clear()
    try:
        with pytest.raises(render.RenderUnavailable, match="nonexistent"):
            render.gl_backend()
        assert issubclass(render.RenderUnavailable, RuntimeError)
    finally:
        render.gl_backend.cache_clear()
