"""Output files: VTK through meshio (optional ``io`` extra), JSON, and atomic replacement.

Every writer here goes through :func:`atomic_write`: the data goes to a temporary file in the
target's directory, which is renamed over the target only once it is complete. An error or
Ctrl-C part-way leaves the earlier file as it was, never a truncated one.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile

import numpy as np

__all__ = ["write_vtu", "write_json", "atomic_write"]


@contextlib.contextmanager
def atomic_write(path):
    """Yield a temporary path in ``path``'s directory that replaces ``path`` on success.

    Write the whole output to the yielded name; when the block ends without an exception the
    file is synced and renamed over ``path``. The temporary file sits in the same directory
    (a rename across file systems is not atomic) and keeps ``path``'s suffix, so writers that
    pick a format from the name still see it. On any exception, ``KeyboardInterrupt``
    included, it is removed and ``path`` is left as it was.

    Args:
        path: the target file.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    stem, suffix = os.path.splitext(os.path.basename(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{stem}.", suffix=f".part{suffix}", dir=folder)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        # mkstemp creates the file 0600; give it the permissions a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_json(path, obj, **dump_kw) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (see :func:`atomic_write`)."""
    with atomic_write(path) as tmp, open(tmp, "w") as fh:
        json.dump(obj, fh, **dump_kw)
        fh.write("\n")


def write_vtu(path, cloud_or_points, fields: dict) -> None:
    """Write particles and point data to a ``.vtu`` file that ParaView opens.

    The file is written to a temporary name and renamed (:func:`atomic_write`).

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
    mesh = meshio.Mesh(pts3, cells, point_data=data)
    with atomic_write(path) as tmp:
        mesh.write(tmp, file_format="vtu")
