"""Execute every notebooks/*.ipynb top to bottom at small sizes (MFPM_SMALL=1).

Each notebook is one test case, so a failure names the notebook; any cell that raises fails it.
Needs the ``test`` extra (nbclient, nbformat, ipykernel, matplotlib).
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import ipykernel  # noqa: F401  (all in the test extra: a missing one fails, it never skips)
import matplotlib  # noqa: F401
import nbclient
import nbformat
import pytest

NOTEBOOKS_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOKS_DIR.glob("*.ipynb"))


def test_notebooks_exist():
    assert len(NOTEBOOKS) >= 6, f"expected the six notebooks in {NOTEBOOKS_DIR}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch, tmp_path):
    # The kernel inherits this process's environment when it starts. It imports the mfpm_jax
    # that this test imports (the checked-out tree, installed or not). The notebooks enable the
    # persistent compilation cache; conftest turns it off for the tests, and should it be on
    # (MFPM_JAX_NO_CACHE=0), the kernel writes to a cache of its own, never the user's.
    monkeypatch.setenv("MFPM_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.setenv("MFPM_JAX_CACHE_DIR", str(tmp_path / "jax_cache"))
    root = str(NOTEBOOKS_DIR.parent)
    path_env = os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))
    monkeypatch.setenv("PYTHONPATH", path_env)
    nb = nbformat.read(path, as_version=4)
    # timeout is per cell and generous: the CI machine is small and shared.
    # kernel "python3": jupyter_client launches a kernelspec whose argv[0] is "python" with
    # sys.executable, so the kernel runs in this interpreter's environment.
    client = nbclient.NotebookClient(
        nb,
        kernel_name="python3",
        timeout=1800,
        resources={"metadata": {"path": str(NOTEBOOKS_DIR)}},
    )
    # The kernel's own stderr goes to a file: at shutdown it is interrupted, and its
    # KeyboardInterrupt traceback would otherwise print after the test summary. The file is
    # shown when the notebook fails.
    log = tmp_path / "kernel_stderr.txt"
    with open(log, "w") as err_file:
        try:
            client.execute(stderr=err_file, stdout=subprocess.DEVNULL)
        except nbclient.exceptions.CellExecutionError as err:
            pytest.fail(
                f"{path.name}: a cell raised:\n{err}\nkernel stderr:\n{log.read_text()}",
                pytrace=False,
            )
