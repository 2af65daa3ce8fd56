"""Kinematic quantities of the docking: rotations, tilt, insertion depth, lateral offset,
and the contact wrench that B's tip exerts on A's docking device."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

# Roles of geoms in the contact bookkeeping.
ROLE_NONE, ROLE_TIP, ROLE_DOCK, ROLE_FRAME_A, ROLE_FRAME_B = 0, 1, 2, 3, 4


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix (body to world) of a unit quaternion (w, x, y, z)."""
    q = q / jnp.linalg.norm(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_angle(rot: jax.Array) -> jax.Array:
    """Angle (rad) between a rotation and the identity: arccos((tr R - 1) / 2), eq. (12)."""
    return jnp.arccos(jnp.clip((jnp.trace(rot) - 1.0) / 2.0, -1.0, 1.0))


def tilt_deg(rot: jax.Array) -> jax.Array:
    """Angle (degrees) between the body z axis and world z: roll and pitch together."""
    return jnp.degrees(jnp.arccos(jnp.clip(rot[2, 2], -1.0, 1.0)))


def depth_and_lateral(
    pos_a: jax.Array, rot_a: jax.Array, tip_world: jax.Array, mouth_a: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Insertion depth delta (along A's +y from the mouth; negative outside) and the tip
    end's distance d_xz from the barrel axis, both in A's frame."""
    q = rot_a.T @ (tip_world - pos_a) - mouth_a
    return q[1], jnp.sqrt(q[0] ** 2 + q[2] ** 2 + 1e-12)


@struct.dataclass
class ContactLayout:
    """Static facts about the MJX contact array, read once from the compiled model."""

    geom_role: np.ndarray = struct.field(pytree_node=False)  # (ngeom,) role of each geom
    geom_on_a: np.ndarray = struct.field(pytree_node=False)  # (ngeom,) bool, geom on A
    idx3: np.ndarray = struct.field(pytree_node=False)  # contacts with condim 3
    addr3: np.ndarray = struct.field(pytree_node=False)  # their first efc row
    idx1: np.ndarray = struct.field(pytree_node=False)  # contacts with condim 1
    addr1: np.ndarray = struct.field(pytree_node=False)


def geom_roles(mj_model) -> tuple[np.ndarray, np.ndarray]:
    """(role of each geom, whether it is on A), by the names `model.build_mjcf` gives."""
    a_body = mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_BODY, "A")
    role = np.zeros(mj_model.ngeom, np.int32)
    for g in range(mj_model.ngeom):
        name = mj_model.geom(g).name
        if name == "B_tip":
            role[g] = ROLE_TIP
        elif name.startswith(("A_stave", "A_funnel")) or name == "A_cap":
            role[g] = ROLE_DOCK
        elif name.startswith(("A_arm", "A_hull")):
            role[g] = ROLE_FRAME_A
        elif name.startswith("B_arm"):
            role[g] = ROLE_FRAME_B
    return role, np.asarray(mj_model.geom_bodyid == a_body)


def contact_layout(mj_model, mjx_data) -> ContactLayout:
    role, on_a = geom_roles(mj_model)
    ct = mjx_data._impl.contact
    dim = np.asarray(ct.dim)
    addr = np.asarray(ct.efc_address)
    if not set(np.unique(dim)) <= {1, 3}:
        raise ValueError(f"unexpected contact dimensions {sorted(set(dim))}; expected 1 and 3")
    return ContactLayout(
        geom_role=role,
        geom_on_a=on_a,
        idx3=np.nonzero(dim == 3)[0],
        addr3=addr[dim == 3],
        idx1=np.nonzero(dim == 1)[0],
        addr1=addr[dim == 1],
    )


@struct.dataclass
class ContactSummary:
    wrench: jax.Array  # (6,) force and torque on A's device from B's tip, world frame
    dock_contact: jax.Array  # bool: tip touches the barrel, funnel or cap
    frame_contact: jax.Array  # bool: any frame-to-frame/tip/barrel crash contact
    penetration: jax.Array  # deepest penetration (m, >= 0) among docking contacts


def contact_summary(layout: ContactLayout, mjx_data, ref_point: jax.Array) -> ContactSummary:
    """Sum the docking contact forces on A; torque about `ref_point` (the barrel mouth)."""
    ct = mjx_data._impl.contact
    efc_force = mjx_data._impl.efc_force
    role = jnp.asarray(layout.geom_role)[ct.geom]  # (ncon, 2)
    on_a = jnp.asarray(layout.geom_on_a)[ct.geom]
    active = ct.dist < 0.0

    # Pyramidal cone, condim 3: four edge forces per contact (MuJoCo's decoding).
    rows = efc_force[layout.addr3[:, None] + np.arange(4)[None, :]]
    mu = ct.friction[layout.idx3]
    f_local = jnp.stack(
        [rows.sum(-1), (rows[:, 0] - rows[:, 1]) * mu[:, 0], (rows[:, 2] - rows[:, 3]) * mu[:, 1]],
        axis=-1,
    )
    frame = ct.frame[layout.idx3]
    f_world = jnp.einsum("ck,ckj->cj", f_local, frame)  # force on geom2 from geom1
    r3 = role[layout.idx3]
    is_dock = ((r3[:, 0] == ROLE_TIP) & (r3[:, 1] == ROLE_DOCK)) | (
        (r3[:, 1] == ROLE_TIP) & (r3[:, 0] == ROLE_DOCK)
    )
    sign = jnp.where(on_a[layout.idx3, 1], 1.0, -1.0)
    f_on_a = f_world * (sign * is_dock)[:, None]
    torque = jnp.cross(ct.pos[layout.idx3] - ref_point, f_on_a)
    wrench = jnp.concatenate([f_on_a.sum(0), torque.sum(0)])

    dock_active = is_dock & active[layout.idx3]
    r1 = role[layout.idx1]
    frame_pair = (r1[:, 0] >= ROLE_FRAME_A) | (r1[:, 1] >= ROLE_FRAME_A)
    frame_active = frame_pair & active[layout.idx1]
    pen = jnp.max(jnp.where(dock_active, -ct.dist[layout.idx3], 0.0), initial=0.0)
    return ContactSummary(
        wrench=wrench,
        dock_contact=jnp.any(dock_active),
        frame_contact=jnp.any(frame_active),
        penetration=pen,
    )
