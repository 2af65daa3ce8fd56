"""The MJCF built from a config: what MuJoCo compiles from it, checked on the host (no MJX)."""

import math

import mujoco
import numpy as np
import pytest

from dockjax.sim import default_config, geometry, model


def _config(**over):
    c = default_config()
    c.update(over)
    return c


def _names(m, kind, n):
    return [mujoco.mj_id2name(m, kind, i) for i in range(n)]


@pytest.mark.parametrize("staves", [3, 8])
def test_counts_follow_the_stave_count(staves):
    m = model.build_model(_config(barrel_staves=staves))
    # Per quadrotor: 2 arms, hub, 4 rotor discs; A adds staves, funnel, plate, hull, strut;
    # B adds the tip and its strut; the ground.
    assert m.ngeom == 1 + 2 * 7 + (2 * staves + 3) + 2
    assert (m.nbody, m.njnt, m.nq, m.nv, m.nu, m.nsite) == (3, 2, 14, 12, 8, 10)
    assert m.npair == 2 * staves + 1 + len(model.FRAME_PAIRS)
    names = [n for n in _names(m, mujoco.mjtObj.mjOBJ_GEOM, m.ngeom) if n]
    assert len(names) == len(set(names))


def test_options_and_bodies_follow_the_config():
    c = _config(substeps=3, solver_iterations=5, solver_ls_iterations=2, mass=1.5)
    m = model.build_model(c)
    assert m.opt.timestep == pytest.approx(c.ctrl_dt / 3)
    np.testing.assert_allclose(m.opt.gravity, [0, 0, -c.gravity])
    assert (m.opt.iterations, m.opt.ls_iterations) == (5, 2)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    # Geoms have no density, so each body carries exactly the configured mass and inertia.
    np.testing.assert_allclose(m.body_mass[1:], [1.5, 1.5])
    np.testing.assert_allclose(m.body_inertia[1:], [c.inertia, c.inertia], rtol=1e-6)
    np.testing.assert_allclose(m.body_pos[1], c.a_target)
    np.testing.assert_allclose(m.body_pos[2][[0, 2]], np.asarray(c.a_target)[[0, 2]])
    assert m.body_pos[2][1] < c.a_target[1] - c.docked_offset  # B starts out of the barrel


def test_actuators_are_rotor_thrusts_with_reaction_torque():
    c = default_config()
    m = model.build_model(c)
    f_max = c.mass * c.gravity * c.thrust_to_weight / 4
    np.testing.assert_allclose(m.actuator_ctrlrange, np.tile([0.0, f_max], (8, 1)), rtol=1e-7)
    yaw = np.array(model.rotor_yaw_signs() * 2, float)
    expected = np.zeros((8, 6))
    expected[:, 2], expected[:, 5] = 1.0, yaw * c.torque_to_thrust
    np.testing.assert_allclose(m.actuator_gear, expected, rtol=1e-7)
    sites = _names(m, mujoco.mjtObj.mjOBJ_SITE, m.nsite)
    for i in range(8):
        q, k = "AB"[i // 4], i % 4
        assert sites[m.actuator_trnid[i, 0]] == f"{q}_rotor{k + 1}"
        np.testing.assert_allclose(m.site_pos[m.actuator_trnid[i, 0]],
                                   model.rotor_positions(c)[k], atol=1e-9)
    # Hover takes 1 / thrust_to_weight of full thrust on every rotor.
    assert 4 * f_max / c.thrust_to_weight == pytest.approx(c.mass * c.gravity)
    np.testing.assert_allclose(np.linalg.norm(model.rotor_positions(c)[:, :2], axis=1), c.arm_length)


def test_only_the_tip_and_the_frames_collide():
    c = default_config()
    m = model.build_model(c)
    # Collisions come from the explicit pairs only: no geom has contype/conaffinity.
    assert not m.geom_contype.any() and not m.geom_conaffinity.any()
    role, on_a = geometry.geom_roles(m)
    roles = np.sort(np.stack([role[m.pair_geom1], role[m.pair_geom2]], 1), axis=1)
    dock = m.pair_dim == 3
    assert dock.sum() == 2 * c.barrel_staves + 1 and (m.pair_dim[~dock] == 1).all()
    assert (roles[dock] == [geometry.ROLE_TIP, geometry.ROLE_DOCK]).all()
    np.testing.assert_allclose(m.pair_friction[dock, :2], c.contact_friction)
    np.testing.assert_allclose(m.pair_solref[dock], np.tile(c.contact_solref, (dock.sum(), 1)))
    np.testing.assert_array_equal(on_a[m.pair_geom1] ^ on_a[m.pair_geom2], True)  # B against A
    crash = {tuple(r) for r in roles[~dock]}
    assert crash == {(geometry.ROLE_TIP, geometry.ROLE_FRAME_A),
                     (geometry.ROLE_FRAME_A, geometry.ROLE_FRAME_B)}


def test_staves_ring_the_barrel_and_flare_into_the_funnel():
    c = _config(barrel_staves=6, funnel_angle_deg=30.0)
    mouth = np.asarray(c.barrel_mouth)
    ring = c.barrel_radius + c.stave_radius
    geoms = model.barrel_geoms(c)
    assert [g for g, _, _ in geoms] == [f"{k}{i}" for i in range(6) for k in ("stave", "funnel")]
    staves = [(p0, p1) for g, p0, p1 in geoms if g.startswith("stave")]
    funnel = [(p0, p1) for g, p0, p1 in geoms if g.startswith("funnel")]
    for p0, p1 in staves:
        np.testing.assert_allclose(np.hypot(*(p0 - mouth)[[0, 2]]), ring)
        np.testing.assert_allclose(p1 - p0, [0, c.barrel_depth, 0], atol=1e-12)
        assert p0[1] == pytest.approx(mouth[1])
    flare = ring + math.tan(math.radians(30.0)) * c.guide_length
    for (p0, p1), (s0, _) in zip(funnel, staves, strict=True):
        np.testing.assert_allclose(p1, s0)  # the funnel stave ends where its stave starts
        np.testing.assert_allclose(np.hypot(*(p0 - mouth)[[0, 2]]), flare)
        assert p0[1] == pytest.approx(mouth[1] - c.guide_length)
    angles = sorted(math.atan2(p0[2] - mouth[2], p0[0] - mouth[0]) % (2 * math.pi) for p0, _ in staves)
    np.testing.assert_allclose(np.diff(angles), 2 * math.pi / 6)


def _docked_contacts(c, extra_depth):
    """Contacts with B at its docked pose pushed `extra_depth` (m) further into the barrel."""
    m = model.build_model(c)
    d = mujoco.MjData(m)
    b = np.asarray(c.a_target) - np.array([0.0, c.docked_offset - extra_depth, 0.0])
    d.qpos[7:10] = b
    mujoco.mj_forward(m, d)
    geoms = _names(m, mujoco.mjtObj.mjOBJ_GEOM, m.ngeom)
    return {(geoms[d.contact.geom1[i]], geoms[d.contact.geom2[i]]): d.contact.dist[i]
            for i in range(d.ncon)}


def test_docked_pose_rests_the_tip_on_the_plate():
    """At the docked pose the tip end reaches barrel_depth and touches the bottom plate; 1 mm
    back it touches nothing, 1 mm further it presses the plate alone, that 1 mm deep."""
    c = default_config()
    a = np.asarray(c.a_target)
    tip = a - np.array([0.0, c.docked_offset, 0.0]) + np.asarray(c.tip_end)
    depth, lateral = geometry.depth_and_lateral(a, np.eye(3), tip, np.asarray(c.barrel_mouth))
    assert float(depth) == pytest.approx(c.barrel_depth, abs=1e-6) and float(lateral) < 1e-5
    assert _docked_contacts(c, -0.001) == {}
    pressed = _docked_contacts(c, 0.001)
    assert set(pressed) == {("B_tip", "A_cap")}
    assert pressed["B_tip", "A_cap"] == pytest.approx(-0.001, abs=1e-6)
