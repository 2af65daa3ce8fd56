"""A trained policy: the actor network, the eq. (9) normaliser around it, and its file.

A policy maps a raw observation to a raw action: normalise, run the actor's MLP (ReLU hidden
layers, linear output, the learners' `Actor`), de-normalise. `act` is that map; `sample` draws
around it as PPO explores, N(actor(obs_n), exp(log_std)) in the normalised action space.

The file is one small, pickle-free `.npz`: `actor/<layer>/<kernel|bias>` arrays,
`normalizer/<field>` arrays (eps as a 0-d array), `meta` a 0-d unicode array holding JSON.
The architecture is read back from the weight shapes. A JSON file of the same name may sit
beside it (the pipeline's and the shipped policies' provenance).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
import zlib
from collections import Counter
from collections.abc import Mapping
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from dockjax.errors import InputError
from dockjax.normalization import Normalizer

FORMAT = "dockjax-policy-v1"
_NORMALIZER_FIELDS = ("obs_mean", "obs_std", "act_mean", "act_std")
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # an .npz is a zip archive (or an empty one)
_EXPORTED = "give a policy file that dockjax exported (WORKDIR/policies/NAME.npz)"

# The env fields left out of a policy's env-config hash: every other field (the world and the
# solver, the quadrotors, the docking device, contact, the controller, the starts, limits and
# success rules, the task, the noise levels) shapes what the policy meets. The reward's weights
# do not change an episode's outcome, and sensor noise on or off is each evaluation's choice.
_NOT_HASHED = frozenset({
    "alpha_rot", "alpha_pos", "alpha_guide", "alpha_force", "guide_r_max", "guide_r_min",
    "force_target", "fail_penalty", "force_error_cap", "success_bonus", "noise",
})
# The randomized-dynamics section and the static fields only it uses: with randomization off, a
# nominal episode is the same whatever they hold, so they count only when it is on.
_RANDOMIZATION_ONLY = frozenset({"randomization", "max_latency_steps", "wind_drag", "gust_tau",
                                 "gust_length_scale", "drift_tau"})
# The controller's thrust-scale estimator: off (rate 0), its fields change nothing.
_ESTIMATOR_ONLY = frozenset({"thrust_estimation_rate", "thrust_scale_limits"})
# The mixer: at the paper's ("clip", the default) the field changes nothing a policy saw.
_PAPER_MIXER = "clip"


class PolicyFileError(InputError):
    """A policy file that is missing, unreadable, or not one of dockjax's. `path` names it."""

    def __init__(self, path: str, message: str):
        super().__init__(f"{path}: {message}")
        self.path = path


# ---------------------------------------------------------------------------------------------
# The network and what a policy does with it


def layer_names(actor_params) -> list[str]:
    """hidden_0 .. hidden_{n-1}, out: the actor's layers in order."""
    n = 0
    while f"hidden_{n}" in actor_params:
        n += 1
    if "out" not in actor_params or len(actor_params) != n + 1:
        raise ValueError(f"not an Actor parameter tree: layers {sorted(actor_params)} "
                         "(expected hidden_0..hidden_{n-1} and out)")
    return [f"hidden_{i}" for i in range(n)] + ["out"]


def _dense(layer, x):
    # The operations of flax's nn.Dense, so that a policy acts exactly as its learner's Actor.
    y = jax.lax.dot_general(x, layer["kernel"], (((x.ndim - 1,), (0,)), ((), ())))
    return y + jnp.reshape(layer["bias"], (1,) * (y.ndim - 1) + (-1,))


def actor_mean(actor_params, obs_n):
    """The actor's MLP: normalised observation(s) (..., obs_dim) -> normalised action(s)."""
    names = layer_names(actor_params)
    x = obs_n
    for name in names[:-1]:
        x = jax.nn.relu(_dense(actor_params[name], x))
    return _dense(actor_params[names[-1]], x)


def act(actor_params, normalizer: Normalizer, raw_obs):
    """Raw observation(s) (..., obs_dim) -> raw action(s) (..., act_dim), deterministic."""
    raw_obs = jnp.asarray(raw_obs, jnp.float32)
    chex.assert_axis_dimension(raw_obs, -1, normalizer.obs_dim)
    action_n = actor_mean(actor_params, normalizer.normalize_obs(raw_obs))
    chex.assert_axis_dimension(action_n, -1, normalizer.act_dim)
    return normalizer.denormalize_action(action_n)


def sample(actor_params, normalizer: Normalizer, log_std, raw_obs, key):
    """Raw action(s) drawn from N(actor(obs_n), exp(log_std)) in the normalised action space,
    where one sigma means as much for all eight dimensions."""
    mean = actor_mean(actor_params, normalizer.normalize_obs(raw_obs))
    action_n = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return normalizer.denormalize_action(action_n)


# ---------------------------------------------------------------------------------------------
# The env a policy belongs to


def env_config_hash(env_config, nominal: bool = False) -> str:
    """sha256 of the env config's hashed fields (all but `_NOT_HASHED`, the randomization
    fields unless randomization is on, the thrust estimator's unless it is on) as canonical
    JSON (sorted keys, tuples as lists); a ConfigDict or a plain dict. `nominal`: as if
    randomization were off, the world whose airframes a randomized training drew around."""
    text = json.dumps(_hashed_fields(env_config, nominal), sort_keys=True, separators=(",", ":"),
                      default=list)
    return hashlib.sha256(text.encode()).hexdigest()


def _as_dict(env_config) -> dict:
    return env_config.to_dict() if hasattr(env_config, "to_dict") else dict(env_config)


def _hashed_fields(env_config, nominal: bool) -> dict:
    d = _as_dict(env_config)
    randomized = bool((d.get("randomization") or {}).get("enabled", False)) and not nominal
    dropped = _NOT_HASHED if randomized else _NOT_HASHED | _RANDOMIZATION_ONLY
    if not d.get("thrust_estimation_rate"):
        dropped = dropped | _ESTIMATOR_ONLY
    if d.get("mixer", _PAPER_MIXER) == _PAPER_MIXER:
        dropped = dropped | {"mixer"}
    return {k: v for k, v in d.items() if k not in dropped}


def nominal_world_differences(trained, env_config) -> dict[str, tuple[Any, Any]]:
    """{field: (trained value, this value)} of the top-level fields in which two env configs'
    nominal worlds hash differently (None where a config lacks the field); `trained` as a
    policy's JSON records it."""
    a, b = _hashed_fields(trained, True), _hashed_fields(env_config, True)
    raw_a, raw_b = _as_dict(trained), _as_dict(env_config)
    text = lambda x: json.dumps(x, sort_keys=True, default=list)  # noqa: E731  tuples as lists
    return {k: (raw_a.get(k), raw_b.get(k)) for k in sorted(set(a) | set(b))
            if text(a.get(k)) != text(b.get(k)) and text(raw_a.get(k)) != text(raw_b.get(k))}


def sidecar(path: str) -> dict:
    """The JSON kept beside a policy file (NAME.json for NAME.npz), or {} where there is none."""
    try:
        with open(os.path.splitext(path)[0] + ".json") as f:
            side = json.load(f)
    except (OSError, ValueError):
        return {}
    return side if isinstance(side, dict) else {}


def recorded_env_hash(path: str, meta: Mapping, nominal: bool = False) -> str | None:
    """The env-config hash a policy file records, else that of the env config in the JSON
    beside it, else None. `nominal` (see `env_config_hash`): the nominal world's hash, from
    the file's `nominal_env_config_sha256` or the JSON's env config."""
    key = "nominal_env_config_sha256" if nominal else "env_config_sha256"
    if isinstance(meta.get(key), str):
        return meta[key]
    env = sidecar(path).get("env")
    return env_config_hash(env, nominal) if isinstance(env, dict) else None


# ---------------------------------------------------------------------------------------------
# The file


def save_policy(path: str, actor_params, normalizer: Normalizer, meta: dict | None = None,
                env_config=None) -> None:
    """Write the policy file; with `env_config` (the env it was trained in) its meta records
    `env_config_sha256`, which `dockjax.evaluate` checks against the env it runs in."""
    meta = dict(meta or {})
    if env_config is not None:
        meta["env_config_sha256"] = env_config_hash(env_config)
        meta["nominal_env_config_sha256"] = env_config_hash(env_config, nominal=True)
    arrays = {}
    for layer, leaves in actor_params.items():
        for name, value in leaves.items():
            arrays[f"actor/{layer}/{name}"] = np.asarray(value, np.float32)
    for field in _NORMALIZER_FIELDS:
        arrays[f"normalizer/{field}"] = np.asarray(getattr(normalizer, field), np.float32)
    arrays["normalizer/eps"] = np.asarray(normalizer.eps, np.float64)
    arrays["meta"] = np.asarray(json.dumps({**meta, "format": FORMAT}))
    _check(_unflatten(arrays), arrays)  # refuse to write a file load_policy would reject
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    # Write-then-rename: a reader never sees a half-written policy file.
    tmp = f"{path}.tmp"
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(tmp, "wb") as f:
        f.write(buf.getvalue())
    os.replace(tmp, path)


def load_policy(path: str, obs_dim: int | None = None, act_dim: int | None = None):
    """-> (actor_params, normalizer, meta). `obs_dim`/`act_dim`, when given, are enforced.
    A file that is missing, corrupt or not a policy file raises PolicyFileError naming it."""
    arrays = _read_arrays(path)
    try:
        params = _unflatten(arrays)
        _check(params, arrays, obs_dim, act_dim)
        meta = json.loads(str(arrays["meta"]))
    except ValueError as e:  # json's errors are ValueErrors too
        raise PolicyFileError(path, f"not a dockjax policy file or not one for this env: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise PolicyFileError(path, f"key 'meta' has format {found!r}, not {FORMAT}; {_EXPORTED}")
    actor_params = {
        layer: {name: jnp.asarray(v) for name, v in leaves.items()}
        for layer, leaves in params.items()
    }
    normalizer = Normalizer(
        **{f: jnp.asarray(arrays[f"normalizer/{f}"]) for f in _NORMALIZER_FIELDS},
        eps=float(arrays["normalizer/eps"]),
    )
    return actor_params, normalizer, meta


def _unflatten(arrays: dict) -> dict:
    params: dict = {}
    for key, value in arrays.items():
        parts = key.split("/")
        if parts[0] == "actor":
            if len(parts) != 3:
                raise ValueError(f"policy file key {key!r} is not actor/<layer>/<param>")
            params.setdefault(parts[1], {})[parts[2]] = value
    return params


def _expect(arrays: dict, key: str, shape: tuple) -> None:
    if key not in arrays:
        raise ValueError(f"policy file is missing key {key!r}")
    if tuple(arrays[key].shape) != shape:
        raise ValueError(
            f"policy file key {key!r} has shape {tuple(arrays[key].shape)}, expected {shape}"
        )


def _dim(arrays: dict, key: str, axis: int) -> int | None:
    a = arrays.get(key)
    return int(a.shape[axis]) if a is not None and a.ndim >= 1 else None


def _vote(*dims: int | None) -> int | None:
    """Each layer width is visible in three arrays; the majority wins, so the error names the
    one array that disagrees rather than its innocent neighbours."""
    seen = [d for d in dims if d is not None]
    return Counter(seen).most_common(1)[0][0] if seen else None


def _check(params: dict, arrays: dict, obs_dim: int | None = None, act_dim: int | None = None):
    """Every kernel must chain from obs_dim to act_dim through the hidden layers, and the
    normaliser must match both ends."""
    for key in ("meta", "normalizer/eps", "actor/out/kernel"):
        if key not in arrays:
            raise ValueError(f"policy file is missing key {key!r}")
    n_hidden = 0
    while f"hidden_{n_hidden}" in params:
        n_hidden += 1
    layers = [f"hidden_{i}" for i in range(n_hidden)] + ["out"]
    unknown = set(params) - set(layers)
    if unknown:
        raise ValueError(f"policy file has unexpected key 'actor/{sorted(unknown)[0]}/...'")
    obs_dim = obs_dim or _vote(_dim(arrays, "normalizer/obs_mean", 0),
                               _dim(arrays, "normalizer/obs_std", 0),
                               _dim(arrays, f"actor/{layers[0]}/kernel", 0))
    act_dim = act_dim or _vote(_dim(arrays, "normalizer/act_mean", 0),
                               _dim(arrays, "normalizer/act_std", 0),
                               _dim(arrays, "actor/out/kernel", -1))
    widths = [_vote(_dim(arrays, f"actor/hidden_{i}/kernel", -1),
                    _dim(arrays, f"actor/hidden_{i}/bias", 0),
                    _dim(arrays, f"actor/{layers[i + 1]}/kernel", 0))
              for i in range(n_hidden)]
    sizes = [obs_dim, *widths, act_dim]
    for i, layer in enumerate(layers):
        _expect(arrays, f"actor/{layer}/kernel", (sizes[i], sizes[i + 1]))
        _expect(arrays, f"actor/{layer}/bias", (sizes[i + 1],))
        extra = set(params[layer]) - {"kernel", "bias"}
        if extra:
            raise ValueError(f"policy file has unexpected key 'actor/{layer}/{sorted(extra)[0]}'")
    for field in ("obs_mean", "obs_std"):
        _expect(arrays, f"normalizer/{field}", (obs_dim,))
    for field in ("act_mean", "act_std"):
        _expect(arrays, f"normalizer/{field}", (act_dim,))


def _read_arrays(path: str) -> dict:
    """Every array of the .npz at `path`, or a PolicyFileError that says what is wrong with it.
    The file is checked to be a zip archive first: numpy would read anything else as a
    pickle, which a policy file never is."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except FileNotFoundError:
        raise PolicyFileError(path, f"no such file; {_EXPORTED}") from None
    except OSError as e:
        raise PolicyFileError(path, f"cannot be read ({e.strerror or e}); {_EXPORTED}") from None
    if head not in _ZIP_MAGIC:
        raise PolicyFileError(path, f"not a policy file (not an .npz archive); {_EXPORTED}")
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (zipfile.BadZipFile, EOFError, OSError, zlib.error) as e:
        raise PolicyFileError(path, f"truncated or corrupt .npz ({type(e).__name__}); copy or "
                                    "export the policy again") from None
    except ValueError as e:
        if "allow_pickle" in str(e):  # object arrays, which save_policy never writes
            raise PolicyFileError(path, f"holds arrays of Python objects, not a policy file; "
                                        f"{_EXPORTED}") from None
        raise PolicyFileError(path, "corrupt .npz (an array header does not parse); copy or "
                                    "export the policy again") from None
