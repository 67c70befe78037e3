"""Each script in examples/ runs at a small size and gets its one headline number right.

The examples are imported as modules (their ``run()`` is the whole study; ``__main__`` only
parses arguments), so a change that breaks them fails here instead of in a user's hands.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_examples_import_no_private_scene_modules():
    for path in EXAMPLES.glob("*.py"):
        text = path.read_text()
        assert "scenes._" not in text and "scenes import _" not in text, path.name


def test_inverse_kirsch_recovers_E_from_a_50_percent_off_start():
    out = _load("inverse_kirsch").run(n=300, steps=8)
    # the start is 50 % off; 8 L-BFGS steps on 20 noisy sensors get within a few per cent
    assert abs(out["E_error"]) < 0.05, out["E_error"]
    assert out["losses"][-1] < 1e-2 * out["losses"][0]


@pytest.mark.slow  # gradients through a whole simulation: compile-heavy (README, tests)
def test_inverse_bar_recovers_E_from_a_20_percent_off_start():
    out = _load("inverse_bar").run(n=60, t_end=1.2, steps=3)
    # the start is 20 % off in E and sigma0; three L-BFGS steps bring E within 5 %
    assert abs(out["E_error"]) < 0.05, out["E_error"]


@pytest.mark.slow  # gradients with respect to every moved particle: compile-heavy
def test_layout_kirsch_lowers_the_hole_loss():
    out = _load("layout_kirsch").run(n=200, steps=3)
    assert out["losses"][-1] < 0.9 * out["losses"][0], out["losses"]
    assert np.isfinite(out["after"]["sif_error"])


@pytest.mark.parametrize("name", ["inverse_kirsch", "inverse_bar", "layout_kirsch"])
def test_examples_have_a_run_function(name):
    assert callable(_load(name).run)
