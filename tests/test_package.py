import subprocess
import sys


def test_import_keeps_stdout_clean():
    """`--json` output is read from stdout, so importing the package must print nothing there
    (MJX prints a note about its missing Warp backend at import)."""
    out = subprocess.run([sys.executable, "-c", "import dockjax.sim, dockjax.evaluate"],
                         capture_output=True, text=True, check=True)
    assert out.stdout == ""
