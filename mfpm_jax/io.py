"""VTK output through meshio (optional ``io`` extra)."""

from __future__ import annotations

import numpy as np

__all__ = ["write_vtu"]


def write_vtu(path, cloud_or_points, fields: dict) -> None:
    """Write particles and point data to a ``.vtu`` file that ParaView opens.

    Args:
        path: output file name.
        cloud_or_points: an :class:`mfpm_jax.Cloud` or ``[N, dim]`` points.
        fields: dict from name to ``[N]``, ``[N, dim]`` or ``[N, dim, dim]`` arrays. Vectors
            are padded to 3 components and tensors to 3x3 (flattened to 9), as VTK expects.
    """
    try:
        import meshio
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("write_vtu needs meshio: pip install 'mfpm_jax[io]'") from err
    pts = np.asarray(getattr(cloud_or_points, "points", cloud_or_points), dtype=np.float64)
    n, dim = pts.shape
    pts3 = np.zeros((n, 3))
    pts3[:, :dim] = pts
    data = {}
    for name, val in fields.items():
        v = np.asarray(val, dtype=np.float64)
        if v.shape[0] != n:
            raise ValueError(f"write_vtu: field {name!r} has {v.shape[0]} rows; expected {n}.")
        if v.ndim == 2:
            w = np.zeros((n, 3))
            w[:, : v.shape[1]] = v
            v = w
        elif v.ndim == 3:
            w = np.zeros((n, 3, 3))
            w[:, : v.shape[1], : v.shape[2]] = v
            v = w.reshape(n, 9)
        data[name] = v
    cells = [("vertex", np.arange(n).reshape(-1, 1))]
    meshio.Mesh(pts3, cells, point_data=data).write(path)
