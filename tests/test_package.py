import os
import subprocess
import sys


def test_import_keeps_stdout_clean():
    """`--json` output is read from stdout, so importing the package must print nothing there
    (MJX prints a note about its missing Warp backend at import)."""
    out = subprocess.run([sys.executable, "-c", "import dockjax.sim, dockjax.evaluate"],
                         capture_output=True, text=True, check=True)
    assert out.stdout == ""


def _xla_flags_after_import(flags: str) -> str:
    env = dict(os.environ, XLA_FLAGS=flags)
    code = "import os, dockjax, jax; jax.numpy.zeros(1).block_until_ready(); print(os.environ['XLA_FLAGS'])"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          env=env).stdout.strip()


def test_import_turns_on_concurrent_cuda_graphs_and_keeps_the_users_flags():
    """The package asks XLA:GPU to run a CUDA graph's independent kernels side by side (a
    known flag: XLA aborts the process on an unknown one, here on the CPU too), after the
    user's own flags, and leaves a user's own setting of it alone."""
    assert _xla_flags_after_import("--xla_cpu_use_fusion_emitters=false") == (
        "--xla_cpu_use_fusion_emitters=false --xla_gpu_graph_enable_concurrent_region=true")
    off = "--xla_gpu_graph_enable_concurrent_region=false"
    assert _xla_flags_after_import(off) == off
