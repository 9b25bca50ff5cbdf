"""The notebooks in notebooks/ (jupytext percent format) execute from top to bottom."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
# opensim_angles.py needs the `opensim` extra (pip install 'skeljax[opensim]'); skipped without it.
NEEDS_OPENSIM = pytest.mark.skipif(importlib.util.find_spec("opensim") is None,
                                   reason="opensim not installed (the skeljax[opensim] extra)")
TIMEOUT = {"opensim_angles.py": 400}  # seconds per cell; its longest cell ≈ 100 s on 2 shared cores


@pytest.mark.parametrize("name", ["paper_figures.py", pytest.param("accuracy.py", marks=pytest.mark.slow),
                                  pytest.param("energy_variants.py", marks=pytest.mark.slow),
                                  # 73–196 s: slow, and run by .ci/run on its own where opensim installed
                                  pytest.param("opensim_angles.py", marks=[NEEDS_OPENSIM, pytest.mark.slow])])
def test_notebook_executes(name, shared_data, tmp_path, monkeypatch):
    monkeypatch.setenv("SKELJAX_DATA", str(shared_data))
    monkeypatch.setenv("SKELJAX_ROOT", str(NOTEBOOKS.parent))
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "1")
    nb = jupytext.read(NOTEBOOKS / name)
    assert sum(c.cell_type == "code" for c in nb.cells) >= 2
    client = nbclient.NotebookClient(nb, timeout=TIMEOUT.get(name, 120), kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
              if "image/png" in o.get("data", {})]
    assert images, "the notebook shows at least one figure"
