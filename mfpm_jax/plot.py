"""Plot helpers (optional ``plot`` extra, matplotlib).

The axis helpers (:func:`scatter`, :func:`convergence`, :func:`time_history`) draw on an axis you
pass, so they work in notebooks with any backend. The file writers (:func:`plot_scene`,
:func:`plot_dynamic`, used by the CLI's ``--plot``) build a ``matplotlib.figure.Figure``
directly, without pyplot, so they never change the session's backend.
"""

from __future__ import annotations

import numpy as np

__all__ = ["scatter", "convergence", "time_history", "plot_scene", "plot_dynamic"]


def _figure(ncols=1, figsize=(6, 4.5)):
    try:
        from matplotlib.figure import Figure
    except ImportError as err:  # pragma: no cover
        raise ImportError("plotting needs matplotlib: pip install 'mfpm_jax[plot]'") from err
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(1, ncols)


def _save(fig, path) -> None:
    """Write the figure to a temporary file beside ``path`` and rename it (atomic)."""
    from .io import atomic_write

    fig.tight_layout()
    with atomic_write(path) as tmp:
        fig.savefig(tmp, dpi=120)


def scatter(ax, points, values, *, s=4, cmap="viridis", label=None):
    """Particles coloured by a field (2D, or the first two coordinates)."""
    p = np.asarray(points)
    sc = ax.scatter(
        p[:, 0],
        p[:, 1] if p.shape[1] > 1 else np.zeros(len(p)),
        c=np.asarray(values),
        s=s,
        cmap=cmap,
    )
    ax.set_aspect("equal")
    ax.figure.colorbar(sc, ax=ax, label=label)
    return sc


def convergence(ax, ns, errors, *, dim: int, label: str = "error", marker="o"):
    """Log-log error against N with the fitted order in h (``h ∝ N^(-1/dim)``) in the legend.

    Args:
        ax: a matplotlib axis.
        ns: ``[m]`` particle counts; errors: ``[m]`` errors (m >= 2).
        dim: spatial dimension (sets h from N).
        label: legend label; the fitted order is appended.

    Returns:
        The fitted order (slope of log error against log h).
    """
    ns, errors = np.asarray(ns, float), np.asarray(errors, float)
    if ns.shape != errors.shape or ns.size < 2:
        raise ValueError("convergence: `ns` and `errors` need the same length, at least 2.")
    h = ns ** (-1.0 / dim)
    order = float(np.polyfit(np.log(h), np.log(errors), 1)[0])
    ax.loglog(ns, errors, marker=marker, label=f"{label} (order {order:.2f} in h)")
    ax.set_xlabel("N (particles)")
    ax.set_ylabel("error")
    ax.legend()
    return order


def time_history(ax, times, values, *, exact=None, label="MFPM", ylabel=None):
    """A quantity against time, with the exact curve ``exact`` (``[T]``) if given."""
    t = np.asarray(times)
    if exact is not None:
        ax.plot(t, np.asarray(exact), "k-", lw=1, label="exact")
    ax.plot(t, np.asarray(values), "o", ms=2.5, label=label)
    ax.set_xlabel("t")
    if ylabel:
        ax.set_ylabel(ylabel)
    ax.legend()


def plot_scene(scene, disc, sol, path) -> None:
    """sigma_xx over the particles; for kirsch also sigma_xx along the hole edge vs exact."""
    x = np.asarray(disc.points)
    sxx = np.asarray(sol.stress[:, 0, 0])
    if scene.name == "kirsch":
        fig, (a0, a1) = _figure(2, (11, 4.5))
        scatter(a0, x, sxx, label="sigma_xx")
        a0.set_title(f"kirsch: sigma_xx, N = {len(x)}")
        r = np.hypot(x[:, 0], x[:, 1])
        on = np.abs(r - r.min()) < 1e-9
        th = np.arctan2(x[on, 1], x[on, 0])
        o = np.argsort(th)
        tt = np.linspace(0, np.pi / 2, 200)
        ex = np.asarray(
            scene.exact_stress(np.stack([r.min() * np.cos(tt), r.min() * np.sin(tt)], 1))
        )[:, 0, 0]
        a1.plot(np.degrees(tt), ex, "k-", label="exact")
        a1.plot(np.degrees(th[o]), sxx[on][o], "o", ms=3, label="MFPM")
        a1.set_xlabel("theta [deg]")
        a1.set_ylabel("sigma_xx on the hole")
        a1.legend()
    else:
        fig, a0 = _figure(1, (6, 5))
        scatter(a0, x, sxx, label="sigma_xx")
        a0.set_title(f"{scene.name}: sigma_xx, N = {len(x)}")
    _save(fig, path)


def plot_dynamic(scene, series: dict, path) -> None:
    """Bar: sigma_xx(t) at x = L/2 and sigma_xx(x) at chosen times vs exact; annulus: error(t)."""
    if scene.name.startswith("impulse_bar"):
        x, t, num, ex = (np.asarray(series[k]) for k in ("x", "t", "num", "exact"))
        fig, (a0, a1) = _figure(2, (12, 4.5))
        j = int(np.argmin(np.abs(x - 0.5)))
        a0.plot(t, ex[:, j], "k-", label="exact series")
        a0.plot(t, num[:, j], "o", ms=2.5, label="MFPM")
        a0.set_xlabel("t")
        a0.set_ylabel(f"sigma_xx at x = {x[j]:.3f}")
        a0.legend()
        for tc in (0.8, 1.3, 1.8, 2.8):
            if tc <= t[-1]:
                i = int(np.argmin(np.abs(t - tc)))
                (line,) = a1.plot(x, ex[i], "-", label=f"exact t = {t[i]:.2f}")
                a1.plot(x, num[i], "o", ms=2, color=line.get_color())
        a1.set_xlabel("x")
        a1.set_ylabel("sigma_xx along the axis")
        a1.legend(fontsize=8)
    else:
        fig, a0 = _figure(1, (6, 4.5))
        a0.semilogy(series["t"], series["err"], "-o", ms=2)
        a0.set_xlabel("t")
        a0.set_ylabel("||u - u_exact|| / max_t ||u_exact||")
        a0.set_title(f"{scene.name}: displacement error")
    _save(fig, path)
