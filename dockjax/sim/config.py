"""Every number of the docking world (SPEC.md §1-§5) as one ml_collections config.

Tags in comments give each value's source: [P] the paper, [R] the authors' RaiSim
environment, [D] our decision. `validate` checks a config before anything compiles.
"""

from __future__ import annotations

import math

import ml_collections
import numpy as np

PAPER_MIXER = "clip"  # the mixer of the paper's controller (config.mixer)


def _world(c):
    c.gravity = 9.81  # [P]
    c.ctrl_dt = 0.005  # 200 Hz control [P]
    # [D] Two physics substeps per control step: contact time constant 0.01 s needs a
    # physics step <= 0.005 s, and halving it keeps the docked wrench steady.
    c.substeps = 2
    # [D] Newton converges in a few iterations for nv = 12. 3 and 3 pass the physics tests,
    # keep the expert's and the fine-tune's success, and run PPO's 34 M steps in 98 s on an
    # H100 where 4 and 6 take 143 s (BENCHMARKS.md, PPO).
    c.solver_iterations = 3
    c.solver_ls_iterations = 3  # [D] line-search trips of each Newton iteration


def _quadrotors(c):
    """Both quadrotors are identical, X layout [R]."""
    c.mass = 2.585
    c.inertia = (0.0685, 0.0834, 0.1501)
    c.arm_length = 0.225
    c.thrust_to_weight = 1.939
    c.torque_to_thrust = 0.0104
    c.motor_tau_up = 0.05  # first-order lag time constant, rising thrust [R]
    c.motor_tau_down = 0.0375  # falling thrust [R]
    c.frame_radius = 0.02  # [D] radius of the two arm capsules that stand for the frame


def _docking_device(c):
    """Docking device geometry, in each body frame [R] unless marked."""
    c.barrel_mouth = (0.0, -0.45, -0.03)  # on A, opening toward -y
    c.barrel_depth = 0.14  # d_b
    c.barrel_radius = 0.04  # inner radius [D]
    c.guide_length = 0.02  # d_g, funnel length [P, Table 1]
    c.funnel_angle_deg = 45.0  # [D] flare of the funnel staves from the barrel axis
    c.barrel_staves = 8  # [D] capsule staves in the ring (and in the funnel)
    c.stave_radius = 0.006  # [D]
    c.tip_end = (0.0, 0.39, -0.03)  # on B, pointing +y
    c.tip_length = 0.125  # d_s
    c.tip_radius = 0.03  # [D] rounded (capsule) nose
    c.docked_offset = 0.70  # B's centre sits this far from A's on -y when docked [R]


def _contact(c):
    """[D]: see tests/sim/test_contact.py for the penetration and steadiness checks."""
    c.contact_solref = (0.01, 1.0)
    c.contact_solimp = (0.95, 0.99, 0.001, 0.5, 2.0)
    c.contact_friction = 0.3
    c.frame_solref = (0.01, 1.0)


def _controller(c):
    """Thrust-omega controller [P eqs. 5-7, R gains]."""
    c.rate_kp = 10.0
    c.rate_ki = 2.0
    c.rate_integral_limit = 1.0  # [D] clamp of each integral of e_Omega (rad)
    c.az_min = -1.0
    c.az_max = 0.939
    c.omega_max = 2.0 * math.pi
    # [D] Rate (1/s) of the controller's thrust-scale estimator (`controller`); 0: off, the
    # paper's controller. Its scale stays within thrust_scale_limits.
    c.thrust_estimation_rate = 0.0
    c.thrust_scale_limits = (0.5, 2.0)
    # How rotor commands are made from [V_z; Omega_dot]: "clip" [P], eq. (6) inverted and each
    # rotor clipped to [0, 1]; "yaw_last" [D], collective, roll and pitch first and the yaw
    # share scaled down to the room the rotors have left, as flight stacks desaturate (a yaw
    # torque that saturates the rotors then costs yaw, not attitude).
    c.mixer = PAPER_MIXER


def _episode(c):
    """Episode [P §4.3, eq. 17]."""
    c.a_target = (0.0, 0.0, 5.0)
    c.b_start_low = (-0.15, -1.5, 4.85)
    c.b_start_high = (0.15, -1.3, 5.15)
    c.max_steps = 2000
    c.success_depth = 0.115  # [R, tightened D]
    c.success_lateral = 0.02
    c.success_tilt_deg = 20.0
    c.success_hold_steps = 200
    c.fail_tilt_deg = 30.0  # [D]
    c.fail_min_z = 0.5  # [R]
    c.bounds_xy = 5.0  # |x|, |y| limit [R]
    c.bounds_z = (0.2, 8.0)  # [R]


def _task(c):
    """Task [P §4.1]: "dock", or "predock", the first stage of the curriculum baselines: fly B
    without touching A to a hover `predock_standoff` behind its docked pose and hold it there."""
    c.task = "dock"
    c.predock_standoff = 0.2  # [D] m along -y; the tip stays ~0.2 m out of the funnel
    c.predock_tolerance = 0.03  # [D] m, distance of B's centre to the pre-dock pose
    c.predock_max_speed = 0.1  # [D] m/s, B's speed while holding
    c.jam_steps = 200  # tip in contact with depth < 0 for longer than this fails [D]


def _noise(c):
    """Observation noise [P §4.3, R]."""
    c.noise = False
    c.noise_pos_std = 0.005
    c.noise_vel_std = 0.01


def _reward(c):
    """Reward [P eqs. 12-16, Table 1]."""
    c.alpha_rot = 0.1
    c.alpha_pos = 1.02
    c.alpha_guide = 1.0
    c.alpha_force = 0.3
    c.guide_r_max = 2.0
    c.guide_r_min = 0.0
    c.force_target = 1.0  # f_yd [R]
    # [D] Failure penalty, weighed against the shaped reward: the best step earns
    # alpha_guide * r_max * dt = 0.01, so at gamma = 0.99 no return exceeds about 1.0, and a
    # body hovering 1.5 m off target earns about -0.8. -2 makes any failure worse than any
    # flight that does not fail; -10 would be worth 1000 best steps and dominate the
    # critics' targets.
    c.fail_penalty = -2.0
    # [D] Cap on |f_y - f_yd| in r_F (N); None: uncapped, as eq. (15). One impact step of the
    # expert's data reached 1183 N, -1.77 in one step, more than a whole docked episode earns.
    c.force_error_cap = 10.0
    # [D] Reward added at the step a docking succeeds. The episode ends there, so without it
    # finishing the 1 s hold throws away the continuation value of staying docked (about
    # 0.0078 a step, ~0.78 at gamma 0.99), and a return maximiser learns to hover docked and
    # never finish. 1.0 = alpha_guide * r_max * dt / (1 - 0.99): at least what staying docked
    # could earn. 0.0: the paper's reward.
    c.success_bonus = 1.0


def _randomization(c):
    """Per-env true dynamics [D] (`dynamics.Dynamics`). The world fields are static; the
    `randomization` section gives, per factor, the (low, high) range `dynamics.sample` draws
    from at reset when `enabled` (under all the defaults the expert docks about 1 % of noisy
    episodes; configs/robust.py narrows three of them); off, every reset gets the nominal
    model. A range at its nominal point (1, 1 for scales, 0, 0 for
    offsets, speeds and stds) reproduces the nominal env exactly."""
    c.max_latency_steps = 4  # [D] capacity of the action queue: 20 ms at 200 Hz
    # [D] Linear drag, N per m/s of wind: rotor drag, linear in airspeed, is what dominates a
    # quadrotor's drag at a few m/s; 0.3 N s/m (0.12 per kg of this 2.6 kg airframe) is of
    # the order reported for small quadrotors. A 1 m/s wind then pushes 0.3 N, 1.2 % of the
    # weight, a 0.7 deg lean to hold station; bluff-body drag (0.5 rho Cd A v^2, A ~ 0.05
    # m^2) is ten times less at 1 m/s. Only the wind's part k (wind + gust) is applied: the
    # nominal model has no drag on the body's own velocity, and adding one only under
    # randomization would change the nominal flight, not just disturb it.
    c.wind_drag = 0.3
    c.gust_tau = 0.5  # [D] s, correlation time of the OU gusts
    # [D] m per axis (x, y, z): gusts at two points d apart correlate as exp(-d / L) per axis,
    # so two vehicles 0.7-1.5 m apart feel nearly one gust, as they do outdoors: Dryden's
    # low-altitude scales (MIL-HDBK-1797) at the 5 m the pair flies at are L_u = L_v = h /
    # (0.177 + 0.000823 h)^1.2 = 36.6 m and L_w = h = 5 m (h in ft in the formula), which give
    # correlations of 0.98 horizontally and 0.87 vertically when docked. 0 on an axis: A's and
    # B's gusts are independent there (all zeros: each body its own OU process).
    c.gust_length_scale = (36.6, 36.6, 5.0)
    c.drift_tau = 2.0  # [D] s, correlation time of the OU drift of A's target
    r = ml_collections.ConfigDict()
    r.enabled = False
    r.mass_a = (0.85, 1.15)  # true mass (and inertia) of A over nominal
    r.mass_b = (0.85, 1.15)
    r.com_offset = (-0.01, 0.01)  # m, per body and axis, in the body frame
    r.motor_gain = (0.9, 1.1)  # per rotor: true thrust coefficient over nominal
    r.motor_tau_scale = (0.8, 1.5)  # per vehicle: true motor time constants over nominal
    r.latency_steps = (0, 2)  # integer control steps the applied action lags
    r.noise_scale = (0.5, 2.0)  # times noise_pos_std / noise_vel_std; replaces `noise`'s 0 or 1
    r.wind_speed = (0.0, 1.0)  # m/s, horizontal, heading uniform
    r.gust_std = (0.0, 0.5)  # m/s, stationary std per body per axis
    r.drift_std = (0.0, 0.03)  # m, stationary std per axis of A's target
    c.randomization = r


SECTIONS = (_world, _quadrotors, _docking_device, _contact, _controller, _episode, _task,
            _noise, _reward, _randomization)
"""The config's parts in their order; each sets its own fields and no other's."""


def default_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    for section in SECTIONS:
        section(c)
    return c


def max_target_distance(c: ml_collections.ConfigDict, margin: float = 1.0) -> float:
    """The farthest a body can be from its target while the episode runs: the far corner of the
    flight box from either target, plus `margin` (m) for the step on which it leaves the box."""
    a = np.asarray(c.a_target, np.float64)
    b = a - np.array([0.0, float(c.docked_offset), 0.0])
    corners = np.array([[x, y, z] for x in (-c.bounds_xy, c.bounds_xy)
                        for y in (-c.bounds_xy, c.bounds_xy) for z in c.bounds_z], np.float64)
    far = max(np.linalg.norm(corners - t, axis=1).max() for t in (a, b))
    return float(far + margin)


def _positive(c, name):
    v = c[name]
    if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
        raise ValueError(f"config.{name} = {v!r}: must be a finite number > 0")


def _nonneg(c, name):
    v = c[name]
    if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
        raise ValueError(f"config.{name} = {v!r}: must be a finite number >= 0")


def _vector(c, name, n, positive=False):
    v = c[name]
    try:
        vals = [float(x) for x in v]
    except TypeError as e:
        raise ValueError(f"config.{name} = {v!r}: must be a sequence of {n} numbers") from e
    if len(vals) != n or not all(math.isfinite(x) for x in vals):
        raise ValueError(f"config.{name} = {v!r}: must be {n} finite numbers")
    if positive and not all(x > 0 for x in vals):
        raise ValueError(f"config.{name} = {v!r}: every entry must be > 0")
    return vals


POSITIVE = (
    "gravity", "ctrl_dt", "mass", "arm_length", "thrust_to_weight", "torque_to_thrust",
    "motor_tau_up", "motor_tau_down", "frame_radius", "barrel_depth", "barrel_radius",
    "guide_length", "stave_radius", "tip_length", "tip_radius", "docked_offset",
    "contact_friction", "rate_kp", "rate_integral_limit", "omega_max", "success_depth",
    "success_lateral", "success_tilt_deg", "fail_tilt_deg",
    "predock_standoff", "predock_tolerance", "predock_max_speed",
)
MIXERS = (PAPER_MIXER, "yaw_last")
NONNEGATIVE = ("rate_ki", "thrust_estimation_rate", "noise_pos_std", "noise_vel_std",
               "alpha_rot", "alpha_pos", "alpha_guide", "alpha_force", "force_target")
COUNTS = ("substeps", "solver_iterations", "solver_ls_iterations", "max_steps",
          "success_hold_steps", "jam_steps")


def _check_ranges(c):
    for name in POSITIVE:
        _positive(c, name)
    for name in NONNEGATIVE:
        _nonneg(c, name)
    for name in COUNTS:
        v = c[name]
        if not (isinstance(v, int) and v >= 1):
            raise ValueError(f"config.{name} = {v!r}: must be an integer >= 1")
    for name in ("a_target", "barrel_mouth", "tip_end"):
        _vector(c, name, 3)


def _check_quadrotor(c):
    inertia = _vector(c, "inertia", 3, positive=True)
    if max(inertia) > sum(inertia) - max(inertia) + 1e-12:
        raise ValueError(f"config.inertia = {c.inertia!r}: violates the triangle inequality")
    if c.thrust_to_weight <= 1.0:
        raise ValueError(f"config.thrust_to_weight = {c.thrust_to_weight!r}: must be > 1 to hover")
    if not c.az_min < c.az_max:
        raise ValueError(f"config.az_min/az_max = {c.az_min}/{c.az_max}: need az_min < az_max")
    if c.az_min < -1.0:
        raise ValueError(f"config.az_min = {c.az_min!r}: must be >= -1 (no negative thrust)")
    if c.mixer not in MIXERS:
        raise ValueError(f"config.mixer = {c.mixer!r}: one of {MIXERS}")
    lo, hi = _vector(c, "thrust_scale_limits", 2, positive=True)
    if not lo <= 1.0 <= hi:
        raise ValueError(f"config.thrust_scale_limits = {c.thrust_scale_limits!r}: must be "
                         "(low, high) with low <= 1 <= high (1: the model's thrust)")


def _check_device(c):
    if not (isinstance(c.barrel_staves, int) and 3 <= c.barrel_staves <= 64):
        raise ValueError(f"config.barrel_staves = {c.barrel_staves!r}: must be an integer in [3, 64]")
    if not 0.0 < c.funnel_angle_deg < 90.0:
        raise ValueError(f"config.funnel_angle_deg = {c.funnel_angle_deg!r}: must be in (0, 90)")
    if c.stave_radius >= c.barrel_radius:
        raise ValueError(f"config.stave_radius = {c.stave_radius!r}: must be < barrel_radius")
    if c.tip_radius >= c.barrel_radius:
        raise ValueError(
            f"config.tip_radius = {c.tip_radius!r}: must be < barrel_radius ({c.barrel_radius})"
        )
    if c.tip_length <= 2 * c.tip_radius:
        raise ValueError(f"config.tip_length = {c.tip_length!r}: must exceed 2 * tip_radius")
    if c.success_depth > c.barrel_depth:
        raise ValueError(
            f"config.success_depth = {c.success_depth!r}: must be <= barrel_depth ({c.barrel_depth})"
        )


def _check_contact(c):
    # The physics step must resolve the contact time constant (MuJoCo: timeconst >= 2 dt).
    phys_dt = c.ctrl_dt / c.substeps
    for name in ("contact_solref", "frame_solref"):
        ref = _vector(c, name, 2, positive=True)
        if ref[0] < 2 * phys_dt - 1e-12:
            raise ValueError(
                f"config.{name}[0] = {ref[0]}: must be >= 2 * ctrl_dt / substeps = {2 * phys_dt}"
            )
    imp = _vector(c, "contact_solimp", 5)
    if not (0 < imp[0] <= imp[1] < 1 and imp[2] > 0):
        raise ValueError(
            f"config.contact_solimp = {c.contact_solimp!r}: need 0 < d0 <= dwidth < 1, width > 0"
        )


def _check_reward(c):
    if not c.guide_r_min <= c.guide_r_max:
        raise ValueError("config.guide_r_min must be <= config.guide_r_max")
    if not (isinstance(c.fail_penalty, int | float) and c.fail_penalty <= 0):
        raise ValueError(f"config.fail_penalty = {c.fail_penalty!r}: must be <= 0")
    if not (isinstance(c.success_bonus, int | float) and math.isfinite(c.success_bonus)
            and c.success_bonus >= 0):
        raise ValueError(f"config.success_bonus = {c.success_bonus!r}: must be a finite number >= 0")
    if c.force_error_cap is not None:
        _positive(c, "force_error_cap")


def _check_episode(c):
    if c.success_tilt_deg > c.fail_tilt_deg or c.fail_tilt_deg >= 90:
        raise ValueError(
            "config.fail_tilt_deg must be in [success_tilt_deg, 90); "
            f"got {c.fail_tilt_deg} with success_tilt_deg {c.success_tilt_deg}"
        )
    low, high = _vector(c, "b_start_low", 3), _vector(c, "b_start_high", 3)
    for i, axis in enumerate("xyz"):
        if not low[i] <= high[i]:
            raise ValueError(
                f"config.b_start_low/high: empty start box on {axis} "
                f"({low[i]} > {high[i]}); need low <= high"
            )
    zb = _vector(c, "bounds_z", 2)
    if not zb[0] < zb[1]:
        raise ValueError(f"config.bounds_z = {c.bounds_z!r}: need lower < upper")
    if c.task not in ("dock", "predock"):
        raise ValueError(f"config.task = {c.task!r}: must be 'dock' or 'predock'")
    if c.max_steps < c.success_hold_steps:
        raise ValueError("config.max_steps must be >= config.success_hold_steps")


# Randomization ranges by the bound their low must respect: > 0, >= 0, or none.
RANGES_POSITIVE = ("mass_a", "mass_b", "motor_gain", "motor_tau_scale")
RANGES_NONNEGATIVE = ("noise_scale", "wind_speed", "gust_std", "drift_std")
RANGES_FREE = ("com_offset",)
RANDOMIZATION_FIELDS = ("enabled", *RANGES_POSITIVE, *RANGES_NONNEGATIVE, *RANGES_FREE,
                        "latency_steps")


def _range(c, name):
    v = c.randomization[name]
    where = f"config.randomization.{name} = {v!r}"
    try:
        low, high = (float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: must be a (low, high) pair of numbers") from None
    if not (math.isfinite(low) and math.isfinite(high)):
        raise ValueError(f"{where}: must be finite")
    if not low <= high:
        raise ValueError(f"{where}: need low <= high")
    return low, high, where


def _check_randomization(c):
    cap = c.max_latency_steps
    if not (isinstance(cap, int) and not isinstance(cap, bool) and cap >= 0):
        raise ValueError(f"config.max_latency_steps = {cap!r}: must be an integer >= 0")
    _nonneg(c, "wind_drag")
    _positive(c, "gust_tau")
    if any(x < 0 for x in _vector(c, "gust_length_scale", 3)):
        raise ValueError(f"config.gust_length_scale = {c.gust_length_scale!r}: every entry must be >= 0 "
                         "(0: A's and B's gusts independent on that axis)")
    _positive(c, "drift_tau")
    r = c.randomization
    if not isinstance(r, ml_collections.ConfigDict):
        raise ValueError(f"config.randomization = {r!r}: must be a section (ConfigDict)")
    unknown = sorted(set(r.keys()) - set(RANDOMIZATION_FIELDS))
    if unknown:
        raise ValueError(f"unknown env config field(s) {['randomization.' + k for k in unknown]}; "
                         f"known: {sorted(RANDOMIZATION_FIELDS)}")
    if not isinstance(r.enabled, bool):
        raise ValueError(f"config.randomization.enabled = {r.enabled!r}: must be a bool")
    for name in RANGES_POSITIVE + RANGES_NONNEGATIVE + RANGES_FREE:
        low, _, where = _range(c, name)
        if name in RANGES_POSITIVE and not low > 0:
            raise ValueError(f"{where}: low must be > 0")
        if name in RANGES_NONNEGATIVE and not low >= 0:
            raise ValueError(f"{where}: low must be >= 0")
    low, high, where = _range(c, "latency_steps")
    if not all(isinstance(x, int) and not isinstance(x, bool) for x in r.latency_steps):
        raise ValueError(f"{where}: must be integers")
    if not 0 <= low <= high <= cap:
        raise ValueError(f"{where}: need 0 <= low <= high <= max_latency_steps ({cap})")


def validate(c: ml_collections.ConfigDict) -> None:
    """Raise ValueError naming the first field outside its allowed range: single fields'
    ranges first, then the relations between fields, part by part."""
    for check in (_check_ranges, _check_quadrotor, _check_device, _check_contact, _check_reward,
                  _check_episode, _check_randomization):
        check(c)


def merge(base: ml_collections.ConfigDict, overrides) -> ml_collections.ConfigDict:
    """A copy of `base` with `overrides` (a mapping, partial at any depth) merged in: a nested
    section keeps the fields the overrides leave out. A field `base` lacks, at any depth,
    raises ValueError."""
    out = base.copy_and_resolve_references()
    _check_known(out, overrides, "")
    out.update(overrides)
    return out


def _check_known(base, overrides, prefix):
    unknown = sorted(prefix + k for k in overrides.keys() if k not in base)
    if unknown:
        raise ValueError(f"unknown env config field(s) {unknown}; known: "
                         f"{sorted(prefix + k for k in base.keys())}")
    for k, v in overrides.items():
        if isinstance(base[k], ml_collections.ConfigDict):
            if not hasattr(v, "keys"):
                raise ValueError(f"config.{prefix}{k} = {v!r}: must be a mapping of its fields")
            _check_known(base[k], v, f"{prefix}{k}.")


def parse_overrides(spec: str, defaults=None, what: str = "env") -> dict:
    """'substeps=1,barrel_staves=6' -> {'substeps': 1, 'barrel_staves': 6}, each value cast to
    the type of the default it replaces, so a typo or a bad value fails here, before a compile.
    `defaults`: the config to check against (the env's by default); a field whose default is
    None takes a string ("none" for None). A field of a nested section is named with dots and
    comes back nested ('randomization.enabled=true' -> {'randomization': {'enabled': True}});
    a tuple field takes its entries joined by ':' ('randomization.mass_b=1.1:1.3'), as many as
    its default has, each cast to the type of the default's entry."""
    defaults, out = default_config() if defaults is None else defaults, {}
    for item in filter(None, (kv.strip() for kv in spec.split(","))):
        if "=" not in item:
            raise ValueError(f"{what} override {item!r}: expected name=value")
        key, value = (x.strip() for x in item.split("=", 1))
        *path, name = key.split(".")
        section, target = defaults, out
        for part in path:
            if part not in section or not isinstance(section[part], ml_collections.ConfigDict):
                raise ValueError(f"{what} override {key!r}: no section {part!r} in the {what} config")
            section, target = section[part], target.setdefault(part, {})
        if name not in section or isinstance(section[name], ml_collections.ConfigDict):
            raise ValueError(f"{what} override {key!r}: no such field in the {what} config")
        target[name] = _cast(key, value, section[name], what)
    return out


def _cast(key: str, value: str, default, what: str):
    kind = type(default)
    if default is None:
        return None if value.lower() == "none" else value
    if kind is bool:
        return value.lower() in ("1", "true", "yes")
    if kind in (int, float, str):
        try:
            return kind(value)
        except ValueError:
            raise ValueError(
                f"{what} override {key}={value!r}: must be of type {kind.__name__}") from None
    if kind is tuple and default and all(type(x) in (int, float) for x in default):
        parts = value.split(":")
        if len(parts) != len(default):
            raise ValueError(f"{what} override {key}={value!r}: must be {len(default)} numbers "
                             "joined by ':'")
        return tuple(_cast(key, p.strip(), d, what) for p, d in zip(parts, default, strict=True))
    raise ValueError(f"{what} override {key!r}: a {kind.__name__} field cannot be set here")
