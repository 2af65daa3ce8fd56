"""The MJCF of two quadrotors with the barrel (on A) and the tip (on B), built from a config.

MJX collides neither cylinders with boxes nor cones, so the hollow barrel is a ring of
capsule staves along the docking (y) axis, a second ring of shorter staves flared outward
for the guide funnel, and a sphere cap at the bottom; the tip is one capsule whose rounded
end is the tip end. Only the pairs that matter collide, through explicit `<pair>`s.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

ROTOR_XY_SIGNS = ((-1, 1), (1, 1), (1, -1), (-1, -1))
"""Rotor i (1-based) position signs in the body frame, chosen so that eq. (6) holds:
row 2 (roll) has signs (+, +, -, -) = sign(y_i), row 3 (pitch) (+, -, -, +) = -sign(x_i)."""


def rotor_yaw_signs() -> tuple[int, ...]:
    """(-1)^i for rotor i = 1..4: the sign of each rotor's reaction torque about body z."""
    return tuple((-1) ** i for i in range(1, 5))


def rotor_positions(config) -> np.ndarray:
    """(4, 3) rotor positions in the body frame, at arm_length on the diagonals."""
    r = config.arm_length / math.sqrt(2.0)
    return np.array([[sx * r, sy * r, 0.0] for sx, sy in ROTOR_XY_SIGNS])


def _fmt(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.atleast_1d(v))


def _capsule(name, p0, p1, radius, rgba="0.6 0.6 0.6 1"):
    return (
        f'<geom name="{name}" type="capsule" fromto="{_fmt(p0)} {_fmt(p1)}" '
        f'size="{radius:.9g}" rgba="{rgba}"/>'
    )


def barrel_geoms(config) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, from, to) of every barrel and funnel stave, in A's body frame."""
    mouth = np.asarray(config.barrel_mouth, float)
    n = config.barrel_staves
    ring = config.barrel_radius + config.stave_radius
    flare = math.tan(math.radians(config.funnel_angle_deg)) * config.guide_length
    out = []
    for k in range(n):
        phi = 2 * math.pi * (k + 0.5) / n
        u = np.array([math.cos(phi), 0.0, math.sin(phi)])
        # The barrel goes from the mouth (y = mouth_y) toward +y by its depth.
        p_mouth = mouth + ring * u
        p_bottom = p_mouth + np.array([0.0, config.barrel_depth, 0.0])
        out.append((f"stave{k}", p_mouth, p_bottom))
        p_out = mouth + (ring + flare) * u - np.array([0.0, config.guide_length, 0.0])
        out.append((f"funnel{k}", p_out, p_mouth))
    return out


def _plate(c) -> tuple[np.ndarray, float, float]:
    """Centre, half width and half thickness of the barrel's flat bottom plate. A flat plate
    rather than a convex cap: under the convex nose a cap would be laterally unstable, and the
    tip would rattle between staves instead of resting."""
    mouth = np.asarray(c.barrel_mouth, float)
    thickness = c.stave_radius
    center = mouth + np.array([0.0, c.barrel_depth + thickness, 0.0])
    return center, c.barrel_radius + 2 * c.stave_radius, thickness


def _tip_segment(c) -> tuple[np.ndarray, np.ndarray]:
    """The tip capsule's axis ends; its rounded far end reaches `tip_end`."""
    tip_end = np.asarray(c.tip_end, float)
    return (tip_end - np.array([0.0, c.tip_length - c.tip_radius, 0.0]),
            tip_end - np.array([0.0, c.tip_radius, 0.0]))


def _frame_lines(c, name) -> list[str]:
    """Freejoint, inertia, the two arm capsules, the hub and the four rotors of one quadrotor."""
    ixx, iyy, izz = c.inertia
    arm = c.arm_length / math.sqrt(2.0)
    lines = [
        '<freejoint/>',
        f'<inertial pos="0 0 0" mass="{c.mass:.9g}" diaginertia="{ixx:.9g} {iyy:.9g} {izz:.9g}"/>',
        _capsule(f"{name}_arm1", (-arm, -arm, 0), (arm, arm, 0), c.frame_radius, "0.2 0.2 0.2 1"),
        _capsule(f"{name}_arm2", (-arm, arm, 0), (arm, -arm, 0), c.frame_radius, "0.2 0.2 0.2 1"),
        f'<geom name="{name}_hub" type="box" size="0.06 0.06 0.03" rgba="0.3 0.3 0.35 1" '
        'contype="0" conaffinity="0"/>',
    ]
    for i, (x, y, z) in enumerate(rotor_positions(c)):
        lines.append(f'<site name="{name}_rotor{i + 1}" pos="{_fmt((x, y, z))}"/>')
        lines.append(
            f'<geom type="cylinder" pos="{_fmt((x, y, 0.02))}" size="0.1 0.004" '
            'rgba="0.8 0.8 0.8 0.4" contype="0" conaffinity="0"/>'
        )
    return lines


def _barrel_lines(c, name) -> list[str]:
    """A's docking device: staves, funnel, bottom plate, crash hull, strut and mouth site."""
    mouth = np.asarray(c.barrel_mouth, float)
    plate_center, plate_half, plate_t = _plate(c)
    arm = c.arm_length / math.sqrt(2.0)
    lines = [_capsule(f"{name}_{g}", p0, p1, c.stave_radius, "0.9 0.5 0.1 1")
             for g, p0, p1 in barrel_geoms(c)]
    lines.append(
        f'<geom name="{name}_cap" type="box" pos="{_fmt(plate_center)}" '
        f'size="{plate_half:.9g} {plate_t:.9g} {plate_half:.9g}" rgba="0.9 0.5 0.1 1"/>'
    )
    # A hull for frame-against-barrel crashes: never paired with the tip.
    hull_r = c.barrel_radius + 2 * c.stave_radius
    lines.append(
        _capsule(f"{name}_hull", mouth, mouth + np.array([0, c.barrel_depth, 0]), hull_r,
                 "0.9 0.5 0.1 0.0")
    )
    lines.append(
        f'<geom type="capsule" fromto="0 {-arm:.9g} {mouth[2]:.9g} {_fmt(plate_center)}" '
        'size="0.012" rgba="0.4 0.4 0.4 1" contype="0" conaffinity="0"/>'
    )
    lines.append(f'<site name="{name}_mouth" pos="{_fmt(mouth)}"/>')
    return lines


def _tip_lines(c, name) -> list[str]:
    """B's docking device: the tip capsule, its strut and the tip-end site."""
    tip_end = np.asarray(c.tip_end, float)
    tip_a, tip_b = _tip_segment(c)
    arm = c.arm_length / math.sqrt(2.0)
    return [
        _capsule(f"{name}_tip", tip_a, tip_b, c.tip_radius, "0.1 0.5 0.9 1"),
        f'<geom type="capsule" fromto="0 {arm:.9g} {tip_end[2]:.9g} {_fmt(tip_a)}" '
        'size="0.012" rgba="0.4 0.4 0.4 1" contype="0" conaffinity="0"/>',
        f'<site name="{name}_tip_end" pos="{_fmt(tip_end)}"/>',
    ]


def _body(c, name, pos, device_lines) -> str:
    return "\n".join([f'<body name="{name}" pos="{_fmt(pos)}">', *_frame_lines(c, name),
                      *device_lines, "</body>"])


FRAME_PAIRS = (
    ("B_arm1", "A_arm1"), ("B_arm1", "A_arm2"), ("B_arm2", "A_arm1"), ("B_arm2", "A_arm2"),
    ("B_tip", "A_arm1"), ("B_tip", "A_arm2"), ("B_arm1", "A_hull"), ("B_arm2", "A_hull"),
)
"""The crash pairs (condim 1): frame against frame, the tip against A's arms, B's arms
against A's barrel hull."""


def _contact_lines(c) -> list[str]:
    """The tip against every stave, funnel stave and the plate (condim 3, frictional), then
    the crash pairs (condim 1)."""
    sr, si, mu = _fmt(c.contact_solref), _fmt(c.contact_solimp), c.contact_friction
    dock = [f"A_{g}" for g, _, _ in barrel_geoms(c)] + ["A_cap"]
    lines = [
        f'<pair geom1="B_tip" geom2="{g}" condim="3" friction="{mu:.9g} {mu:.9g} 0.005 0.0001 0.0001" '
        f'solref="{sr}" solimp="{si}"/>'
        for g in dock
    ]
    fsr = _fmt(c.frame_solref)
    return lines + [f'<pair geom1="{g1}" geom2="{g2}" condim="1" solref="{fsr}" solimp="{si}"/>'
                    for g1, g2 in FRAME_PAIRS]


def _actuator_lines(c) -> list[str]:
    """One thrust motor per rotor site; its gear adds the rotor's reaction torque about z."""
    f_max = c.mass * c.gravity * c.thrust_to_weight / 4.0
    yaw = rotor_yaw_signs()
    return [
        f'<general name="{q}_motor{i + 1}" site="{q}_rotor{i + 1}" '
        f'gear="0 0 1 0 0 {yaw[i] * c.torque_to_thrust:.9g}" ctrllimited="true" '
        f'ctrlrange="0 {f_max:.9g}"/>'
        for q in ("A", "B") for i in range(4)
    ]


def build_mjcf(config) -> str:
    """MJCF text of the docking world for a validated env config."""
    c = config
    a_pos = np.asarray(c.a_target, float)
    b_pos = a_pos - np.array([0.0, c.docked_offset + 0.8, 0.0])
    return f"""<mujoco model="dockjax_docking">
<compiler angle="radian" autolimits="true"/>
<option timestep="{c.ctrl_dt / c.substeps:.9g}" gravity="0 0 {-c.gravity:.9g}" integrator="Euler"
        solver="Newton" iterations="{c.solver_iterations}" ls_iterations="{c.solver_ls_iterations}"
        cone="pyramidal">
  <flag eulerdamp="disable"/>
</option>
<default><geom contype="0" conaffinity="0" density="0"/></default>
<worldbody>
<light pos="0 -2 9" dir="0 0.3 -1" directional="true"/>
<geom name="ground" type="plane" size="6 6 0.1" rgba="0.35 0.4 0.35 1" contype="0" conaffinity="0"/>
{_body(c, "A", a_pos, _barrel_lines(c, "A"))}
{_body(c, "B", b_pos, _tip_lines(c, "B"))}
</worldbody>
<contact>
{chr(10).join(_contact_lines(c))}
</contact>
<actuator>
{chr(10).join(_actuator_lines(c))}
</actuator>
</mujoco>
"""


def build_model(config) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(build_mjcf(config))
