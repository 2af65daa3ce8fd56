"""notebooks/walkthrough.ipynb runs top to bottom: its code cells, in order, as one script.

No Jupyter needed: the notebook is read with `json` and its code cells run in a fresh Python
process (a cell that raises makes the process exit non-zero), in tmp_path: its outputs go to
runs/walkthrough/ there, and nothing to the temp folder.
"""

import json
import os
import pathlib
import re
import subprocess
import sys

NOTEBOOK = pathlib.Path(__file__).resolve().parents[1] / "notebooks" / "walkthrough.ipynb"


def _code_cells(path):
    nb = json.loads(path.read_text())
    assert nb["nbformat"] == 4
    cells = []
    for cell in nb["cells"]:
        assert cell["cell_type"] in ("markdown", "code"), cell["cell_type"]
        if cell["cell_type"] == "code":
            assert cell["outputs"] == [] and cell["execution_count"] is None, "clear the outputs"
            src = cell["source"]
            cells.append(src if isinstance(src, str) else "".join(src))
    return cells


def test_notebook_runs(tmp_path):
    cells = _code_cells(NOTEBOOK)
    assert len(cells) >= 5
    # Magics and shell escapes would not run outside IPython: keep the notebook plain Python.
    assert not any(ln.lstrip().startswith(("!", "%")) for c in cells for ln in c.splitlines())
    script = tmp_path / "walkthrough.py"
    script.write_text("\n\n".join(f"# --- cell {i}\n{c}" for i, c in enumerate(cells)) + "\n")
    temp = tmp_path / "tmp"
    temp.mkdir()
    env = {**os.environ, "MPLBACKEND": "Agg", "JAX_PLATFORMS": "cpu", "TMPDIR": str(temp)}
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=600)
    out = proc.stdout
    assert proc.returncode == 0, (
        f"notebook failed (rc {proc.returncode}):\n{out[-3000:]}\n{proc.stderr[-5000:]}"
    )

    assert "observation_size=42 action_size=8" in out
    m = re.search(r"expert success rate: ([\d.]+)%", out)
    assert m, out
    assert float(m.group(1)) > 0, "the expert docked in none of the walkthrough's episodes"
    assert re.search(r"TD3BC success rate: [\d.]+%", out), out
    assert re.search(r"\[td3bc\] .*300/300", out) and "TD3BC trained: 300 updates" in out
    assert "| expert, noise off |" in out and "| TD3BC (300 updates), noise off |" in out

    text = "".join("".join(c["source"]) for c in json.loads(NOTEBOOK.read_text())["cells"])
    assert not re.findall(r"<[\w-]+>", text)  # no placeholder like <repo-url> left to fill in
    assert list(temp.iterdir()) == []  # nothing left in the temp folder
    figures = re.findall(r"figure: (\S+\.png)", out)
    assert len(figures) == 2, out
    for f in figures:
        path = pathlib.Path(f)
        assert path.is_relative_to(tmp_path / "runs" / "walkthrough"), f
        assert path.stat().st_size > 1000
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
