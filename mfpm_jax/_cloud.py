"""The particle cloud: positions, boundary tags, outward normals and volumes (host side)."""

from __future__ import annotations

import dataclasses

import numpy as np

from ._checks import check_points, head, host_array

__all__ = ["Cloud"]


@dataclasses.dataclass(frozen=True, eq=False)
class Cloud:
    """A particle cloud with its boundary description.

    Args:
        points: ``[N, dim]`` coordinates, dim in {1, 2, 3}.
        tags: ``[N]`` or ``[N, m]`` ints padded with 0: 0 = interior, t > 0 = boundary set t.
            A corner particle may belong to several sets. None means all interior.
        normals: ``[N, dim]`` or ``[N, m, dim]`` outward normals matching ``tags``; required
            (non-zero) for every boundary set a particle belongs to. They are normalised.
        volumes: ``[N]`` particle volumes, or None to compute bounded Voronoi volumes when a
            discretisation needs them (:func:`mfpm_jax.voronoi_volumes`).

    After construction ``tags`` is always ``[N, m]`` and ``normals`` ``[N, m, dim]``.
    Host-only: the arguments must be concrete.
    """

    points: np.ndarray
    tags: np.ndarray | None = None
    normals: np.ndarray | None = None
    volumes: np.ndarray | None = None

    def __post_init__(self):
        p = check_points(self.points, "Cloud")
        n, dim = p.shape
        if self.tags is None:
            tags = np.zeros((n, 1), dtype=np.int64)
        else:
            tags = np.asarray(host_array(self.tags, "tags", "Cloud"))
            if not np.all(tags == np.round(tags)):
                raise ValueError("Cloud: `tags` must be integers.")
            tags = tags.astype(np.int64)
            if tags.ndim == 1:
                tags = tags[:, None]
            if tags.ndim != 2 or tags.shape[0] != n:
                raise ValueError(
                    f"Cloud: `tags` has shape {np.shape(self.tags)}; expected [N] or [N, m] "
                    f"with N = {n}."
                )
            if tags.min() < 0:
                raise ValueError("Cloud: `tags` must be >= 0 (0 = interior).")
        m = tags.shape[1]
        if self.normals is None:
            if tags.max() > 0:
                raise ValueError(
                    "Cloud: `normals` is None but some particles carry boundary tags; pass the "
                    "outward unit normal of every boundary set, shape [N, dim] or [N, m, dim]."
                )
            normals = np.zeros((n, m, dim))
        else:
            normals = host_array(self.normals, "normals", "Cloud")
            if normals.ndim == 2:
                normals = normals[:, None, :]
            if normals.shape != (n, m, dim):
                raise ValueError(
                    f"Cloud: `normals` has shape {np.shape(self.normals)}; expected "
                    f"[N, dim] = ({n}, {dim}) or [N, m, dim] = ({n}, {m}, {dim}) to match tags."
                )
            if not np.all(np.isfinite(normals)):
                raise ValueError("Cloud: `normals` has NaN or inf entries.")
            length = np.linalg.norm(normals, axis=-1)
            missing = np.flatnonzero(np.any((tags > 0) & (length < 1e-12), axis=1))
            if missing.size:
                raise ValueError(
                    f"Cloud: boundary particle(s) {head(missing)} have a zero normal for one of "
                    f"their tags; give the outward unit normal of every boundary set."
                )
            normals = np.where(
                (tags > 0)[..., None], normals / np.maximum(length, 1e-300)[..., None], 0.0
            )
        volumes = self.volumes
        if volumes is not None:
            volumes = host_array(volumes, "volumes", "Cloud")
            if volumes.shape != (n,):
                raise ValueError(f"Cloud: `volumes` has shape {volumes.shape}; expected ({n},).")
            bad = np.flatnonzero(~(np.isfinite(volumes) & (volumes > 0)))
            if bad.size:
                raise ValueError(f"Cloud: `volumes` must be finite and > 0; see {head(bad)}.")
        object.__setattr__(self, "points", p)
        object.__setattr__(self, "tags", tags)
        object.__setattr__(self, "normals", normals)
        object.__setattr__(self, "volumes", volumes)

    @property
    def n(self) -> int:
        return self.points.shape[0]

    @property
    def dim(self) -> int:
        return self.points.shape[1]

    @property
    def boundary_tags(self) -> tuple[int, ...]:
        """The sorted boundary set labels present (0 excluded)."""
        return tuple(int(t) for t in np.unique(self.tags) if t > 0)

    @property
    def is_boundary(self) -> np.ndarray:
        """``[N]`` bool: particle belongs to at least one boundary set."""
        return np.any(self.tags > 0, axis=1)
