"""Plot helpers, VTK and JSON output, atomic writes, the compilation cache."""

import json
import os
import types

import numpy as np
import pytest

import mfpm_jax as mf


def test_convergence_plot_reports_the_fitted_order():
    from matplotlib.figure import Figure

    ax = Figure().subplots()
    ns = np.array([1e3, 4e3, 1.6e4, 6.4e4])
    order = mf.plot.convergence(ax, ns, 3.0 * ns**-1.0, dim=2, label="sif")  # h^2
    assert order == pytest.approx(2.0, abs=1e-12)
    assert "order 2.00" in ax.get_legend().get_texts()[0].get_text()
    with pytest.raises(ValueError, match="`ns`"):
        mf.plot.convergence(ax, ns, ns[:2], dim=2)
    mf.plot.time_history(ax, [0, 1, 2], [0, 1, 0], exact=[0, 1.1, 0])


def test_write_vtu_round_trip(tmp_path):
    import meshio  # in the test extra

    pts = np.random.default_rng(0).random((20, 2))
    u = np.random.default_rng(1).random((20, 2))
    path = tmp_path / "cloud.vtu"
    mf.io.write_vtu(path, mf.Cloud(pts), {"u": u})
    m = meshio.read(path)
    np.testing.assert_allclose(m.points[:, :2], pts)
    np.testing.assert_allclose(m.point_data["u"][:, :2], u)


class _Interrupting:
    """A JSON value whose serialisation is interrupted after part of the file was written."""


def _interrupt(obj):
    raise KeyboardInterrupt


def test_interrupted_json_writer_leaves_the_old_file(tmp_path):
    path = tmp_path / "report.json"
    mf.io.write_json(path, {"old": 1})
    big = {f"key{i}": list(range(200)) for i in range(200)}  # flushed to disk in parts
    big["zz"] = _Interrupting()
    with pytest.raises(KeyboardInterrupt):
        mf.io.write_json(path, big, default=_interrupt)
    assert json.loads(path.read_text()) == {"old": 1}
    assert os.listdir(tmp_path) == ["report.json"]


def test_interrupted_vtu_and_png_writers_leave_the_old_files(tmp_path, monkeypatch):
    import meshio
    from matplotlib.figure import Figure

    def half(self, path, *a, **kw):
        with open(path, "wb") as fh:
            fh.write(b"partial")
        raise KeyboardInterrupt

    vtu, png = tmp_path / "a.vtu", tmp_path / "b.png"
    vtu.write_text("old vtu")
    png.write_text("old png")
    monkeypatch.setattr(meshio.Mesh, "write", half)
    monkeypatch.setattr(Figure, "savefig", half)
    with pytest.raises(KeyboardInterrupt):
        mf.io.write_vtu(vtu, np.zeros((3, 2)) + np.arange(3)[:, None], {})
    scene = types.SimpleNamespace(name="rod", exact_stress=None)
    disc = types.SimpleNamespace(points=np.arange(6.0).reshape(3, 2))
    sol = types.SimpleNamespace(stress=np.ones((3, 2, 2)))
    with pytest.raises(KeyboardInterrupt):
        mf.plot.plot_scene(scene, disc, sol, png)
    assert vtu.read_text() == "old vtu" and png.read_text() == "old png"
    assert sorted(os.listdir(tmp_path)) == ["a.vtu", "b.png"]


def test_atomic_write_replaces_the_file_with_normal_permissions(tmp_path):
    path = tmp_path / "x.json"
    mf.io.write_json(path, [1, 2])
    assert json.loads(path.read_text()) == [1, 2]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask


@pytest.mark.parametrize(
    "sizes, run",
    [
        ((500, 4000), "mf.solve_static(mf.scenes.kirsch(n=n).discretize()).stress"),
        ((300, 2400), "mf.simulate(mf.scenes.impulse_bar(n=n).discretize(), 0.5).displacement"),
    ],
    ids=["static", "dynamic"],
)
def test_persistent_cache_entries_do_not_grow_with_the_cloud(tmp_path, sizes, run):
    # The compiled programs take the cloud's tables as arguments: one closed over would be a
    # constant of its program, and every cloud would add a copy of it to the cache directory.
    import subprocess
    import sys

    code = f"""
import os, sys, jax
jax.config.update("jax_enable_x64", True)
import mfpm_jax as mf
d = sys.argv[1]
mf.enable_compilation_cache(d)
total = lambda: sum(os.path.getsize(os.path.join(d, f)) for f in os.listdir(d))
for n in {sizes}:
    before = total()
    jax.block_until_ready({run})
    print(total() - before)
"""
    # XLA's default passes, as a user's run compiles (the suite's fast settings emit
    # executables whose sizes do not show the constants)
    drop = ("MFPM_JAX_NO_CACHE", "JAX_DISABLE_MOST_OPTIMIZATIONS", "XLA_FLAGS")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "c")],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    )
    small, large = (int(v) for v in out.stdout.split())
    assert small > 0 and large < 1.25 * small, (small, large)


def test_compilation_cache_is_opt_in_and_can_be_turned_off(tmp_path, monkeypatch):
    import subprocess
    import sys

    import jax

    from mfpm_jax._cache import enable_compilation_cache

    monkeypatch.setenv("MFPM_JAX_NO_CACHE", "1")
    before = jax.config.jax_compilation_cache_dir
    assert enable_compilation_cache(str(tmp_path / "c")) is None
    assert jax.config.jax_compilation_cache_dir == before and not (tmp_path / "c").exists()
    # importing the library (and building a scene) sets no cache directory
    code = (
        "import jax, mfpm_jax as mf; mf.scenes.rod_1d(n=20); "
        "print(jax.config.jax_compilation_cache_dir)"
    )
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout.strip() == "None"
    monkeypatch.delenv("MFPM_JAX_NO_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    try:
        path = enable_compilation_cache()
        assert path == str(tmp_path / "xdg" / "mfpm_jax" / "jax") and os.path.isdir(path)
        assert jax.config.jax_compilation_cache_dir == path
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
