"""Plot helpers and VTK output."""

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
