"""Rotations, tilt, insertion depth and geom roles against references (MuJoCo, closed forms)."""

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dockjax.sim import default_config, geometry, model


def _axis_angle_quat(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def test_quat_to_mat_matches_mujoco_and_is_a_rotation():
    qs = np.random.default_rng(0).normal(size=(16, 4)) * 3.0  # not unit: normalised first
    mats = np.asarray(jax.jit(jax.vmap(geometry.quat_to_mat))(jnp.asarray(qs, jnp.float32)))
    for q, r in zip(qs, mats, strict=True):
        ref = np.zeros(9)
        mujoco.mju_quat2Mat(ref, q / np.linalg.norm(q))
        np.testing.assert_allclose(r, ref.reshape(3, 3), atol=1e-6)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-5)


@jax.jit
@jax.vmap
def _angle_and_tilt(q):
    rot = geometry.quat_to_mat(q)
    return geometry.rotation_angle(rot), geometry.tilt_deg(rot)


def test_rotation_angle_and_tilt_of_axis_rotations():
    angles = np.array([0.0, 0.3, 1.2, 2.5, math.pi])
    axes = ((1, 0, 0), (0, 1, 0), (1, 1, 0), (0, 0, 1))
    qs = np.array([_axis_angle_quat(ax, a) for ax in axes for a in angles], np.float32)
    angle, tilt = (np.asarray(x).reshape(len(axes), -1) for x in _angle_and_tilt(qs))
    np.testing.assert_allclose(angle, np.tile(angles, (len(axes), 1)), atol=1e-3)
    # About a horizontal axis the body's z axis tilts by the whole angle; about z, not at all.
    np.testing.assert_allclose(tilt[:3], np.tile(np.degrees(angles), (3, 1)), atol=0.1)
    np.testing.assert_allclose(tilt[3], 0.0, atol=0.1)


def test_depth_and_lateral_are_in_a_frame():
    """A point placed in A's frame at the mouth + (dx, depth, dz) reads back as that depth
    and hypot(dx, dz), wherever A is and however it is turned."""
    mouth = jnp.array([0.0, -0.45, -0.03])
    rng = np.random.default_rng(1)
    quats, pos, local = (jnp.asarray(rng.normal(size=(8, n)), jnp.float32) for n in (4, 3, 3))
    local = 0.1 * local

    @jax.jit
    @jax.vmap
    def measure(q, p, x):
        rot = geometry.quat_to_mat(q)
        return geometry.depth_and_lateral(p, rot, p + rot @ (mouth + x), mouth)

    depth, lateral = measure(quats, pos, local)
    np.testing.assert_allclose(depth, local[:, 1], atol=1e-5)
    np.testing.assert_allclose(lateral, np.hypot(local[:, 0], local[:, 2]), atol=1e-5)


def test_geom_roles_name_every_colliding_geom():
    c = default_config()
    m = model.build_model(c)
    role, on_a = geometry.geom_roles(m)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
    by_role = {r: sorted(n for n, x in zip(names, role, strict=True) if x == r)
               for r in range(5)}
    assert by_role[geometry.ROLE_TIP] == ["B_tip"]
    assert len(by_role[geometry.ROLE_DOCK]) == 2 * c.barrel_staves + 1
    assert by_role[geometry.ROLE_FRAME_A] == ["A_arm1", "A_arm2", "A_hull"]
    assert by_role[geometry.ROLE_FRAME_B] == ["B_arm1", "B_arm2"]
    assert all(on_a[g] == names[g].startswith("A_") for g in range(m.ngeom) if names[g])
    # Every geom in a collision pair has a role.
    assert (role[m.pair_geom1] != geometry.ROLE_NONE).all()
    assert (role[m.pair_geom2] != geometry.ROLE_NONE).all()
