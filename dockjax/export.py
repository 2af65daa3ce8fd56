"""A trained actor taken out of dockjax: ONNX, or one dependency-free C header and source.

    python -m dockjax.export --checkpoint=FILE --format=onnx|c --out=PATH

Either artifact maps the raw 42-d observation (float32, the env's layout) to the 8-d action in
the env's units, [a_z, w_x, w_y, w_z] for A then for B, clipped to the action box: the
observation normalisation, the action de-normalisation and the clip are inside it, so a
deployment feeds sensor values and sends the output to the rate controller as is.

ONNX (opset 17, IR 8): input "obs" float32 [batch, 42], output "action" float32 [batch, 8];
the weights are initializers named as in the policy file ("actor/hidden_0/kernel", ...), the
provenance is in the model's metadata_props. C: `dockjax_policy(const float obs[42],
float act[8])` in NAME.c with NAME.h beside it; float32, const arrays, no heap, no libm.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from dataclasses import dataclass, field

import chex
import jax.numpy as jnp
import ml_collections
import numpy as np

from dockjax import policy as policy_file
from dockjax.normalization import Normalizer
from dockjax.sim import config as env_config
from dockjax.sim.env import ACTION_SIZE, OBS_SIZE

FORMAT = "dockjax-deployed-policy-v1"
OPSET = 17
IR_VERSION = 8  # the IR that opset 17 needs: the oldest runtime that can read the file
INPUT_NAME, OUTPUT_NAME = "obs", "action"
C_FUNCTION = "dockjax_policy"


class ExportError(Exception):
    """An input the user can fix: the message names it, the problem and the remedy."""


@dataclass(frozen=True)
class DeployedPolicy:
    """Everything an artifact holds, as float32 numpy: the actor's dense layers (kernel
    (in, out), bias (out,)), the normalisers' centres and scales (std + eps, as the JAX
    actor adds them, in float32), the action box, and the provenance strings."""

    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    obs_mean: np.ndarray
    obs_scale: np.ndarray
    act_mean: np.ndarray
    act_scale: np.ndarray
    act_low: np.ndarray
    act_high: np.ndarray
    provenance: dict[str, str] = field(default_factory=dict)


def action_box(config) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the 8-d action, float32: the clip the env's controller applies."""
    w = float(config.omega_max)
    low = np.array([config.az_min, -w, -w, -w] * 2, np.float32)
    high = np.array([config.az_max, w, w, w] * 2, np.float32)
    return low, high


def reference_actions(actor_params, normalizer, low, high, obs):
    """The JAX actor as the env sees it, (..., 42) -> (..., 8): what every artifact matches."""
    obs = jnp.asarray(obs, jnp.float32)
    chex.assert_axis_dimension(obs, -1, OBS_SIZE)
    return jnp.clip(policy_file.act(actor_params, normalizer, obs), jnp.asarray(low),
                    jnp.asarray(high))


def provenance(path: str, meta: dict, normalizer) -> tuple[dict[str, str], dict]:
    """(provenance strings, env config dict) of a policy file: its own meta first, the JSON
    beside it second; the env is the one it was trained in where recorded, else the default."""
    side = policy_file.sidecar(path)
    pick = lambda *keys: next((str(d[k]) for k in keys for d in (meta, side) if d.get(k)), None)
    env = side.get("env") if isinstance(side.get("env"), dict) else None
    env_source = "the policy's JSON" if env else "dockjax's default (the policy records none)"
    env = env or env_config.default_config().to_dict()
    dataset, init = pick("dataset"), pick("init_policy_file", "init_from")
    parts = [f"statistics of the dataset {dataset}" if dataset else None,
             f"carried over from the starting policy {init}" if init else None]
    source = "; ".join(p for p in parts if p) or "not recorded in the policy file"
    norm = np.concatenate([np.asarray(getattr(normalizer, f), np.float32).ravel() for f in
                           ("obs_mean", "obs_std", "act_mean", "act_std")])
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    return {
        "format": FORMAT,
        "algo": pick("algo") or "unknown",
        "training_commit": pick("commit") or "unknown",
        "env_config_sha256": policy_file.env_config_hash(env),
        "env_config_source": env_source,
        "env_config": json.dumps(env, sort_keys=True),
        "normalizer_source": source,
        "normalizer_sha256": hashlib.sha256(norm.tobytes()).hexdigest(),
        "normalizer_eps": repr(float(normalizer.eps)),
        "checkpoint": os.path.basename(path),
        "checkpoint_sha256": digest,
    }, env


def load_checkpoint(path: str):
    """(actor_params, normalizer, meta) of a dockjax policy file fit for the docking env, or
    an ExportError naming what is wrong with it."""
    if not os.path.isfile(path):
        raise ExportError(f"--checkpoint={path}: no such file; give a policy .npz (e.g. policies/*.npz)")
    try:
        params, normalizer, meta = policy_file.load_policy(path)
    except policy_file.PolicyFileError as e:
        # The loader's message names the broken part (and, where it can, the remedy).
        raise ExportError(f"--checkpoint={path}: not a dockjax policy file: {e}") from None
    if (normalizer.obs_dim, normalizer.act_dim) != (OBS_SIZE, ACTION_SIZE):
        raise ExportError(f"--checkpoint={path}: a policy of {normalizer.obs_dim}-d observations and "
                          f"{normalizer.act_dim}-d actions; the docking env's are {OBS_SIZE} and "
                          f"{ACTION_SIZE}")
    return params, normalizer, meta


def deployed_policy(path: str) -> tuple[DeployedPolicy, tuple]:
    """The artifact's contents from a policy file, and (actor_params, normalizer) it came from."""
    params, normalizer, meta = load_checkpoint(path)
    prov, env = provenance(path, meta, normalizer)
    low, high = action_box(_as_config(env))
    f32 = lambda x: np.asarray(x, np.float32)
    eps = np.float32(normalizer.eps)  # added in float32, as the JAX actor adds it
    names = policy_file.layer_names(params)
    layers = tuple((f32(params[n]["kernel"]), f32(params[n]["bias"])) for n in names)
    for name, (k, b) in zip(names, layers, strict=True):
        if not (np.isfinite(k).all() and np.isfinite(b).all()):
            raise ExportError(f"--checkpoint={path}: layer {name} holds non-finite weights; "
                              f"export a policy from a run that did not diverge")
    policy = DeployedPolicy(
        layers=layers, obs_mean=f32(normalizer.obs_mean), obs_scale=f32(normalizer.obs_std) + eps,
        act_mean=f32(normalizer.act_mean), act_scale=f32(normalizer.act_std) + eps,
        act_low=low, act_high=high, provenance=prov)
    return policy, (params, normalizer)


def _as_config(env: dict):
    c = env_config.default_config()
    c.update({k: v for k, v in env.items() if k in c})
    return ml_collections.ConfigDict(c)


def _onnx():
    try:
        import onnx
    except ImportError:
        raise ExportError("--format=onnx needs the onnx package: pip install 'dockjax[deploy]'") from None
    return onnx


def onnx_model(policy: DeployedPolicy):
    """The ONNX ModelProto: Sub, Div, (MatMul, Add, Relu)*, MatMul, Add, Mul, Add, Max, Min.
    The box is a Max then a Min, as Clip takes only scalar bounds."""
    onnx = _onnx()
    from onnx import TensorProto, helper, numpy_helper

    inits, nodes = [], []

    def const(name, value):
        inits.append(numpy_helper.from_array(np.asarray(value, np.float32), name))
        return name

    def node(op, inputs, name):
        nodes.append(helper.make_node(op, inputs, [name], name=name))
        return name

    x = node("Sub", [INPUT_NAME, const("normalizer/obs_mean", policy.obs_mean)], "obs_centred")
    x = node("Div", [x, const("normalizer/obs_scale", policy.obs_scale)], "obs_normalized")
    n = len(policy.layers)
    for i, (k, b) in enumerate(policy.layers):
        layer = f"hidden_{i}" if i < n - 1 else "out"
        x = node("MatMul", [x, const(f"actor/{layer}/kernel", k)], f"{layer}/matmul")
        x = node("Add", [x, const(f"actor/{layer}/bias", b)], f"{layer}/add")
        if i < n - 1:
            x = node("Relu", [x], f"{layer}/relu")
    x = node("Mul", [x, const("normalizer/act_scale", policy.act_scale)], "action_scaled")
    x = node("Add", [x, const("normalizer/act_mean", policy.act_mean)], "action_raw")
    x = node("Max", [x, const("action_box/low", policy.act_low)], "action_above_low")
    nodes.append(helper.make_node("Min", [x, const("action_box/high", policy.act_high)],
                                  [OUTPUT_NAME], name="action_clipped"))
    graph = helper.make_graph(
        nodes, "dockjax_policy",
        [helper.make_tensor_value_info(INPUT_NAME, TensorProto.FLOAT, ["batch", OBS_SIZE])],
        [helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["batch", ACTION_SIZE])],
        initializer=inits)
    model = helper.make_model(graph, producer_name="dockjax", ir_version=IR_VERSION,
                              opset_imports=[helper.make_opsetid("", OPSET)],
                              doc_string=_doc(policy))
    helper.set_model_props(model, {**policy.provenance, "input": f"{INPUT_NAME} float32 [batch, {OBS_SIZE}]",
                                   "output": f"{OUTPUT_NAME} float32 [batch, {ACTION_SIZE}]",
                                   "action_low": _floats(policy.act_low),
                                   "action_high": _floats(policy.act_high)})
    onnx.checker.check_model(model, full_check=True)
    return model


def _floats(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.asarray(v).ravel())


def _doc(policy: DeployedPolicy) -> str:
    widths = [k.shape[1] for k, _ in policy.layers[:-1]]
    return (f"dockjax docking policy: raw observation ({OBS_SIZE}, env layout: A's position error, "
            f"velocity, rotation matrix row-major, body rates, the contact wrench on A, then B's "
            f"position error from its docked pose, velocity, rotation, body rates) -> action "
            f"({ACTION_SIZE}: a_z, w_x, w_y, w_z for A then B, clipped to the box). MLP "
            f"{OBS_SIZE}-{'-'.join(map(str, widths))}-{ACTION_SIZE}, ReLU; normalisation inside.")


def read_onnx_policy(path: str):
    """(actor_params, Normalizer, (low, high), metadata) of a file this module wrote: the
    weights a JAX evaluation of the same policy needs, read from its initializers."""
    onnx = _onnx()
    from onnx import numpy_helper

    try:
        model = onnx.load(path)
    except Exception as e:  # onnx raises its own DecodeError, OSError, or ValueError
        raise ExportError(f"--onnx={path}: not an ONNX file ({e}); "
                          f"give one written by dockjax.export") from None
    meta = {p.key: p.value for p in model.metadata_props}
    if meta.get("format") != FORMAT:
        raise ExportError(f"--onnx={path}: not a dockjax policy (metadata format "
                          f"{meta.get('format')!r}, expected {FORMAT}); export one with dockjax.export")
    w = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    params = {name.split("/")[1]: {} for name in w if name.startswith("actor/")}
    for name, value in w.items():
        if name.startswith("actor/"):
            params[name.split("/")[1]][name.split("/")[2]] = jnp.asarray(value)
    # eps 0 with std = the stored scale gives the same float32 division as the original.
    norm = Normalizer(obs_mean=jnp.asarray(w["normalizer/obs_mean"]),
                      obs_std=jnp.asarray(w["normalizer/obs_scale"]),
                      act_mean=jnp.asarray(w["normalizer/act_mean"]),
                      act_std=jnp.asarray(w["normalizer/act_scale"]), eps=0.0)
    return params, norm, (w["action_box/low"], w["action_box/high"]), meta


def _c_array(name: str, value: np.ndarray, per_line: int = 6) -> str:
    """A flat const float array (a matrix row-major, its shape in the comment); %.8e keeps 9
    significant digits, which round-trip float32."""
    flat = [f"{float(x):.8e}f" for x in np.asarray(value, np.float32).ravel()]
    rows = [", ".join(flat[i:i + per_line]) for i in range(0, len(flat), per_line)]
    shape = " x ".join(str(d) for d in np.shape(value))
    return (f"/* {shape} */\nstatic const float {name}[{len(flat)}] = {{\n    "
            + ",\n    ".join(rows) + "\n};\n")


def c_sources(policy: DeployedPolicy, header_name: str) -> tuple[str, str]:
    """(header, source) text. Kernels are stored transposed, [out][in], so that each output's
    dot product reads its weights in order."""
    widths = [k.shape[1] for k, _ in policy.layers]
    prov = "\n".join(f" *   {k}: {v}" for k, v in policy.provenance.items())
    guard = "DOCKJAX_POLICY_H"
    header = f"""/* Generated by dockjax.export: do not edit.
 *
 * {_doc(policy)}
 *
 * void {C_FUNCTION}(const float obs[{OBS_SIZE}], float act[{ACTION_SIZE}]);
 *   obs: the raw observation, in the env's units and layout.
 *   act: the action in the env's units, clipped to the action box.
 * Float32 throughout, no heap, no library calls; the hidden activations live on the stack
 * ({sum(widths[:-1]) * 4} bytes). Reentrant.
 *
 * Provenance:
{prov}
 */
#ifndef {guard}
#define {guard}

#ifdef __cplusplus
extern "C" {{
#endif

#define DOCKJAX_POLICY_OBS_DIM {OBS_SIZE}
#define DOCKJAX_POLICY_ACT_DIM {ACTION_SIZE}

void {C_FUNCTION}(const float obs[{OBS_SIZE}], float act[{ACTION_SIZE}]);

#ifdef __cplusplus
}}
#endif

#endif /* {guard} */
"""
    parts = [f'/* Generated by dockjax.export: do not edit. See {header_name}. */\n'
             f'#include "{header_name}"\n\n']
    parts += [_c_array("obs_mean", policy.obs_mean), _c_array("obs_scale", policy.obs_scale),
              _c_array("act_mean", policy.act_mean), _c_array("act_scale", policy.act_scale),
              _c_array("act_low", policy.act_low), _c_array("act_high", policy.act_high)]
    for i, (k, b) in enumerate(policy.layers):
        parts += [_c_array(f"w{i}", k.T), _c_array(f"b{i}", b)]
    parts.append(_c_body(policy))
    return header, "\n".join(parts)


def _c_body(policy: DeployedPolicy) -> str:
    n = len(policy.layers)
    sizes = [OBS_SIZE] + [k.shape[1] for k, _ in policy.layers]
    buf = lambda i: "x" if i == 0 else ("y" if i == n else f"h{i}")
    lines = [
        "/* out[j] = sum_i w[j][i] in[i] + b[j], then ReLU where relu is set. */",
        "static void dense(const float *in, int n_in, const float *w, const float *b, int n_out,",
        "                  float *out, int relu) {",
        "    for (int j = 0; j < n_out; ++j) {",
        "        float s = 0.0f;",
        "        const float *row = w + (long)j * n_in;",
        "        for (int i = 0; i < n_in; ++i) s += row[i] * in[i];",
        "        s += b[j];",
        "        out[j] = (relu && !(s > 0.0f)) ? 0.0f : s;",
        "    }",
        "}",
        "",
        f"void {C_FUNCTION}(const float obs[{OBS_SIZE}], float act[{ACTION_SIZE}]) {{",
        f"    float x[{OBS_SIZE}], y[{ACTION_SIZE}];",
    ]
    lines += [f"    float h{i}[{sizes[i]}];" for i in range(1, n)]
    lines.append(f"    for (int i = 0; i < {OBS_SIZE}; ++i) x[i] = (obs[i] - obs_mean[i]) / obs_scale[i];")
    for i in range(n):
        lines.append(f"    dense({buf(i)}, {sizes[i]}, w{i}, b{i}, {sizes[i + 1]}, {buf(i + 1)}, "
                     f"{int(i < n - 1)});")
    lines += [
        f"    for (int j = 0; j < {ACTION_SIZE}; ++j) {{",
        "        float a = y[j] * act_scale[j] + act_mean[j];",
        "        a = a < act_low[j] ? act_low[j] : a;",
        "        act[j] = a > act_high[j] ? act_high[j] : a;",
        "    }",
        "}",
    ]
    return "\n".join(lines) + "\n"


def _atomic_write(files: dict[str, bytes]) -> None:
    """Every file written to a temporary name first, then renamed: a failure leaves none."""
    tmps = {}
    try:
        for path, data in files.items():
            tmps[path] = f"{path}.tmp{os.getpid()}"
            with open(tmps[path], "wb") as f:
                f.write(data)
        for path, tmp in tmps.items():
            os.replace(tmp, path)
    finally:
        for tmp in tmps.values():
            if os.path.exists(tmp):
                os.remove(tmp)


def _check_out(out: str, fmt: str) -> list[str]:
    """The paths an export to `out` writes, or an ExportError before anything is written."""
    suffix = {"onnx": ".onnx", "c": ".c"}[fmt]
    if not out.endswith(suffix):
        raise ExportError(f"--out={out}: a --format={fmt} export is written to a {suffix} path "
                          f"(e.g. --out=policy{suffix})")
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise ExportError(f"--out={out}: the folder {folder} does not exist; create it first")
    return [out] if fmt == "onnx" else [out, out[:-2] + ".h"]


def export(checkpoint: str, fmt: str, out: str) -> list[str]:
    """Write the artifact of `checkpoint` to `out`; returns the paths written."""
    if fmt not in ("onnx", "c"):
        raise ExportError(f"--format={fmt}: one of onnx, c")
    paths = _check_out(out, fmt)
    policy, _ = deployed_policy(checkpoint)
    if fmt == "onnx":
        _atomic_write({out: onnx_model(policy).SerializeToString()})
    else:
        header, source = c_sources(policy, os.path.basename(paths[1]))
        _atomic_write({paths[0]: source.encode(), paths[1]: header.encode()})
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dockjax.export", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True, help="policy file (.npz) of a trained actor")
    ap.add_argument("--format", required=True, help="onnx, or c (NAME.c with NAME.h beside it)")
    ap.add_argument("--out", required=True, help="output path: FILE.onnx, or FILE.c")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        paths = export(args.checkpoint, args.format, args.out)
    except ExportError as e:
        print(f"dockjax.export: {e}", file=sys.stderr)
        return 2
    print(f"wrote {', '.join(paths)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
