"""One env's true dynamics: how its airframes, motors, sensors and air differ from the
nominal model the controller and the policy assume.

A `Dynamics` is drawn at reset (`sample`, when `config.randomization.enabled`) or passed in
(an evaluation condition), and rides in the env state, so one jitted, vmapped batch flies
many different airframes. Every factor at its nominal point (`nominal`) reproduces the
nominal env exactly: each enters as a multiplication by 1, an addition of 0 or a zero shift.

The disturbances that move during an episode are Ornstein-Uhlenbeck processes, stepped by
their exact discretisation: x' = phi x + std sqrt(1 - phi^2) n, phi = exp(-dt / tau),
n ~ N(0, 1), which keeps the stationary std at `std` for any dt.
"""

from __future__ import annotations

import itertools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class Dynamics:
    """True dynamics of one env (a batch: a leading axis on every leaf)."""

    mass_scale: jax.Array  # (2,) true mass and inertia of A, B over nominal
    com_offset: jax.Array  # (2, 3) centre of mass in each body frame, m
    motor_gain: jax.Array  # (2, 4) each rotor's true thrust (and yaw torque) over commanded
    motor_tau_scale: jax.Array  # (2,) true motor time constants, rising and falling, over nominal
    latency: jax.Array  # () int32 control steps by which the applied action lags the policy's
    noise_scale: jax.Array  # () multiplies the configured sensor noise
    wind: jax.Array  # (3,) steady wind velocity, m/s, world frame, the same on both bodies
    gust_std: jax.Array  # () stationary std of the OU gust velocity, per body per axis, m/s
    drift_std: jax.Array  # () stationary std of the OU drift of A's target, per axis, m


SHAPES = {
    "mass_scale": (2,), "com_offset": (2, 3), "motor_gain": (2, 4), "motor_tau_scale": (2,),
    "latency": (), "noise_scale": (), "wind": (3,), "gust_std": (), "drift_std": (),
}
"""Each field's shape for one env."""

PRIVILEGED_LAYOUT = (
    ("mass_scale", 2), ("com_offset", 6), ("motor_gain", 8), ("motor_tau_scale", 2),
    ("latency", 1), ("noise_scale", 1), ("wind", 3), ("gust_std", 1), ("drift_std", 1),
    ("gust", 6), ("drift", 3),
)
"""`privileged`'s vector, in order: the Dynamics fields flattened row-major (com_offset and
motor_gain A's first), latency as a float, then the current gust velocities (A's, then B's)
and drift offset."""
PRIVILEGED_SIZE = sum(n for _, n in PRIVILEGED_LAYOUT)


def _f32(x, shape):
    return jnp.broadcast_to(jnp.asarray(x, jnp.float32), shape)


def nominal(noise_scale: jax.Array | float = 0.0, mass_scale: jax.Array | float = 1.0) -> Dynamics:
    """The nominal model, with `noise_scale` on the sensor noise and `mass_scale` on both
    bodies' mass and inertia (scalars, traced or not)."""
    return Dynamics(
        mass_scale=_f32(mass_scale, (2,)),
        com_offset=jnp.zeros((2, 3), jnp.float32),
        motor_gain=jnp.ones((2, 4), jnp.float32),
        motor_tau_scale=jnp.ones(2, jnp.float32),
        latency=jnp.zeros((), jnp.int32),
        noise_scale=_f32(noise_scale, ()),
        wind=jnp.zeros(3, jnp.float32),
        gust_std=jnp.zeros((), jnp.float32),
        drift_std=jnp.zeros((), jnp.float32),
    )


# `sample`'s uniform draws, in the order they are cut from its one vector of draws.
_DRAWS = (("mass_a", ()), ("mass_b", ()), ("com_offset", (2, 3)), ("motor_gain", (2, 4)),
          ("motor_tau_scale", (2,)), ("latency_steps", ()), ("noise_scale", ()),
          ("wind_speed", ()), ("wind_heading", ()), ("gust_std", ()), ("drift_std", ()))


def _scaled(u, bounds, integer=False):
    """`u` (uniform on [0, 1)) mapped onto [low, high] (integers: inclusive). A degenerate range
    gives a constant, not a computed value: XLA compiles around a known 1.0 differently from a
    computed one, which can move the last bit of what it multiplies, and a range at its
    nominal point must give the nominal env's program, bit for bit."""
    low, high = (float(x) for x in bounds)
    if low == high:
        return jnp.full(u.shape, low, jnp.int32 if integer else jnp.float32)
    if integer:
        return jnp.minimum(low + jnp.floor(u * (high - low + 1.0)), high).astype(jnp.int32)
    return jnp.float32(low) + jnp.float32(high - low) * u


def sample(rng: jax.Array, randomization) -> Dynamics:
    """One env's dynamics drawn from `randomization` (the env config's section of that name):
    each factor independently and uniformly in its [low, high]. Masses and motor time-constant
    scales are drawn per vehicle, motor gains per rotor, the centre-of-mass offset per body
    and axis, latency as an integer in [low, high] inclusive; the wind blows horizontally, its
    speed uniform in range and its heading uniform on the circle. A range with low == high
    gives exactly that value (a constant of the program). All the draws are cut, in the order
    of `_DRAWS`, from one vector of uniforms drawn with `rng` (one random-bits call, which XLA
    compiles much faster than one a factor)."""
    r = randomization
    sizes = [math.prod(shape) for _, shape in _DRAWS]
    flat = jax.random.uniform(rng, (sum(sizes),), jnp.float32)
    cuts = dict(zip([n for n, _ in _DRAWS],
                    jnp.split(flat, list(itertools.accumulate(sizes))[:-1]), strict=True))
    u = {n: cuts[n].reshape(shape) for n, shape in _DRAWS}
    heading = 2.0 * math.pi * u["wind_heading"]
    direction = jnp.stack([jnp.cos(heading), jnp.sin(heading), jnp.zeros((), jnp.float32)])
    calm = float(r.wind_speed[1]) == 0.0
    wind = jnp.zeros(3, jnp.float32) if calm else _scaled(u["wind_speed"], r.wind_speed) * direction
    return Dynamics(
        mass_scale=jnp.stack([_scaled(u["mass_a"], r.mass_a), _scaled(u["mass_b"], r.mass_b)]),
        com_offset=_scaled(u["com_offset"], r.com_offset),
        motor_gain=_scaled(u["motor_gain"], r.motor_gain),
        motor_tau_scale=_scaled(u["motor_tau_scale"], r.motor_tau_scale),
        latency=_scaled(u["latency_steps"], r.latency_steps, integer=True),
        noise_scale=_scaled(u["noise_scale"], r.noise_scale),
        wind=wind,
        gust_std=_scaled(u["gust_std"], r.gust_std),
        drift_std=_scaled(u["drift_std"], r.drift_std),
    )


def toward_nominal(dynamics: Dynamics, severity: jax.Array) -> Dynamics:
    """`dynamics` moved toward the nominal model: every factor at nominal + severity * (its
    value - nominal), latency rounded to whole steps; a draw of `sample` so moved is a draw
    from ranges shrunk about their nominal points by `severity` (in [0, 1], may be traced).
    At severity >= 1 the dynamics come back unchanged, bit for bit."""
    s = jnp.clip(jnp.asarray(severity, jnp.float32), 0.0, 1.0)
    base = nominal(1.0)

    def move(x, n):
        if jnp.issubdtype(x.dtype, jnp.integer):
            moved = n + jnp.round(s * (x - n).astype(jnp.float32)).astype(x.dtype)
        else:
            moved = n + s * (x - n)
        return jnp.where(s >= 1.0, x, moved)

    return jax.tree.map(move, dynamics, base)


def check(dynamics: Dynamics, batch_shape: tuple[int, ...] = ()) -> Dynamics:
    """`dynamics` with its leaves cast to their dtypes, after checking their shapes."""
    out = {}
    for name, shape in SHAPES.items():
        leaf = getattr(dynamics, name)
        chex.assert_shape(leaf, (*batch_shape, *shape), custom_message=f"Dynamics.{name}")
        out[name] = jnp.asarray(leaf, jnp.int32 if name == "latency" else jnp.float32)
    return Dynamics(**out)


def ou_coefficients(dt: float, tau: float) -> tuple[float, float]:
    """(phi, sqrt(1 - phi^2)) of the exact OU step over `dt` for correlation time `tau`."""
    phi = math.exp(-dt / tau)
    return phi, math.sqrt(-math.expm1(-2.0 * dt / tau))


def ou_step(x: jax.Array, normal: jax.Array, std: jax.Array,
            coefficients: tuple[float, float]) -> jax.Array:
    """One exact OU step of `x`, driven by `normal`, a standard normal draw of its shape; with
    std 0 and x 0 it stays exactly 0."""
    chex.assert_equal_shape((x, normal))
    phi, kick = coefficients
    return phi * x + (std * kick) * normal


def inverse_length_scales(length_scale) -> np.ndarray | None:
    """1 / L per axis of the gusts' spatial correlation, 0 where L is 0 (independent there);
    None where every axis is independent, so the env draws no shared part at all."""
    scale = np.asarray(length_scale, np.float64)
    if not np.any(scale > 0):
        return None
    return np.where(scale > 0, 1.0 / np.where(scale > 0, scale, 1.0), 0.0).astype(np.float32)


def correlated_kicks(own: jax.Array, common: jax.Array, separation: jax.Array,
                     inverse_scale: np.ndarray) -> jax.Array:
    """A's and B's OU kicks (2, 3) with correlation exp(-separation / L) per axis: each body's
    own standard normal draw mixed with one draw they share, each still standard normal. An
    axis of `inverse_scale` 0 (`inverse_length_scales`) stays uncorrelated."""
    chex.assert_shape((own, common), ((2, 3), (3,)))
    inverse = jnp.asarray(inverse_scale)
    rho = jnp.where(inverse > 0, jnp.exp(-separation * inverse), 0.0)
    return jnp.sqrt(rho) * common[None] + jnp.sqrt(1.0 - rho) * own


def privileged_normalization(randomization) -> tuple[np.ndarray, np.ndarray]:
    """(center, scale), each (PRIVILEGED_SIZE,) float32, so that (privileged - center) / scale
    puts every drawn factor of `randomization` in [-1, 1]: a range's midpoint and half-width
    (offsets, wind and stds about 0, by their largest magnitude); the current gust velocities
    and drift offset by their stationary stds' upper bounds, so most of their values fall in
    [-3, 3]. A factor with an empty range gets scale 1 (it is a constant either way)."""
    def mid(lo_hi):
        return 0.5 * (float(lo_hi[0]) + float(lo_hi[1]))

    def half(lo_hi):
        return 0.5 * (float(lo_hi[1]) - float(lo_hi[0]))

    def top(lo_hi):
        return max(abs(float(lo_hi[0])), abs(float(lo_hi[1])))

    r = randomization
    parts = {  # layout name -> (center, scale) of each of its entries
        "mass_scale": ([mid(r.mass_a), mid(r.mass_b)], [half(r.mass_a), half(r.mass_b)]),
        "com_offset": (0.0, top(r.com_offset)),
        "motor_gain": (mid(r.motor_gain), half(r.motor_gain)),
        "motor_tau_scale": (mid(r.motor_tau_scale), half(r.motor_tau_scale)),
        "latency": (mid(r.latency_steps), half(r.latency_steps)),
        "noise_scale": (mid(r.noise_scale), half(r.noise_scale)),
        "wind": (0.0, top(r.wind_speed)),
        "gust_std": (mid(r.gust_std), half(r.gust_std)),
        "drift_std": (mid(r.drift_std), half(r.drift_std)),
        "gust": (0.0, top(r.gust_std)),
        "drift": (0.0, top(r.drift_std)),
    }
    center, scale = [], []
    for name, n in PRIVILEGED_LAYOUT:
        c, w = parts[name]
        center.append(np.broadcast_to(np.asarray(c, np.float32), (n,)))
        scale.append(np.broadcast_to(np.asarray(w, np.float32), (n,)))
    center, scale = np.concatenate(center), np.concatenate(scale)
    return center, np.where(scale > 0, scale, np.float32(1.0)).astype(np.float32)


def privileged(dynamics: Dynamics, gust: jax.Array, drift: jax.Array) -> jax.Array:
    """The true dynamics as one float32 vector (`PRIVILEGED_LAYOUT`), for a privileged critic."""
    d = dynamics
    parts = [d.mass_scale, d.com_offset, d.motor_gain, d.motor_tau_scale, d.latency,
             d.noise_scale, d.wind, d.gust_std, d.drift_std, gust, drift]
    out = jnp.concatenate([jnp.ravel(p).astype(jnp.float32) for p in parts])
    chex.assert_shape(out, (PRIVILEGED_SIZE,))
    return out
