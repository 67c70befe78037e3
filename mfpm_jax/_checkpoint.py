"""Checkpoints of a dynamic run: atomic ``.npz`` files and a JSON manifest.

A checkpoint directory holds

* ``manifest.json``: the run's fingerprint (float precision, particle count, dim, the
  cloud's digests, dt, step count, saved-frame spacing, chunk, scheme, material, loads,
  initial fields, observer), progress (``saves_done``, ``step``, ``status``,
  ``failed``), the name of the state file and the list of frame segments;
* ``state-<step>.npz``: ``u_prev`` and ``u_cur``, each ``[N, dim]`` in the cloud's particle
  order: the interior values of the leapfrog's ``s^{n-1}`` and ``s^n``, and in ``u_prev`` the
  boundary values of ``s^{n-1}`` (damped schemes; zero otherwise). Being indexed by
  particle, not by dof block or device, a state written on one partition restores on any
  other;
* ``frames-<k>.npz``: the frames (or ``observe`` outputs, as flattened pytree leaves
  ``leaf_0, leaf_1, ...``) saved since the previous checkpoint, leading axis = saved time.

Every file is written to a temporary name in the same directory, flushed to disk and renamed
(``os.replace`` is atomic on POSIX and Windows), and the manifest is renamed last, so a crash
at any moment leaves the previous complete checkpoint readable. Why not orbax-checkpoint: the
state is two ``[N, dim]`` arrays and a few integers, numpy writes it without a new runtime
dependency (the package needs only jax, numpy, scipy, optax), and orbax's multi-host
machinery is not needed for arrays gathered in the cloud's order.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import tempfile
import zipfile

import jax
import numpy as np

from ._solve import body_force_at, boundary_rhs

__all__ = [
    "FORMAT",
    "fingerprint",
    "write_segment",
    "write_state",
    "read",
    "clear",
    "interrupted",
]

FORMAT = "mfpm_jax.simulate.checkpoint/1"
MANIFEST = "manifest.json"


def fingerprint(
    disc,
    t_end,
    dt,
    n_steps,
    save_every,
    chunk,
    res,
    material,
    observe,
    *,
    bcs,
    body_force,
    u0,
    v0,
    frame0,
) -> dict:
    """What a checkpoint must match to be resumed: the run's arguments after resolution.

    The cloud enters by its structure's and positions' digests; the loads by their values at
    four times (``0, t_end/3, 2 t_end/3, t_end``), the initial fields ``u0`` and ``v0`` (the
    interior particles' values, ``[nI, dim]`` in the cloud's order) by theirs, and
    ``observe`` by its code and the shapes of its first output (``frame0``). Values enter as
    :func:`_summary` moments, equal where two partitions of one run differ at round-off. The
    device count and the boundary solver are not in it: they change the trajectory only at
    round-off, so a state written by ``mf.simulate`` on one device resumes on a mesh of any
    size and back.
    """
    loads = []
    for t in np.linspace(0.0, float(t_end), 4):
        loads += [*boundary_rhs(disc, bcs, float(t)), body_force_at(disc, body_force, float(t))]
    code = getattr(observe, "__code__", None)
    leaves = [np.asarray(v) for v in jax.tree_util.tree_leaves(frame0)]
    return {
        # first, so that a resume with x64 switched says so before the positions' digest
        "dtype": str(np.asarray(disc.points).dtype),
        "n": disc.n,
        "dim": disc.dim,
        # the cloud itself: another cloud of the same size (another seed, say) is another run
        "structure": disc.structure.fingerprint.hex(),
        "positions": disc.points_digest,
        "t_end": t_end,
        "dt": dt,
        "n_steps": n_steps,
        "save_every": save_every,
        "chunk": chunk,
        "stabilization": [res.kind, res.beta, res.gamma, res.p],
        "material": [float(material.E), float(material.nu), float(material.rho), material.plane],
        "loads": _summary(*loads),
        "initial": _summary(u0, v0),
        "observe": None
        if observe is None
        else {
            "code": None if code is None else _code_digest(code),
            "output": [
                str(jax.tree_util.tree_structure(frame0)),
                [[list(v.shape), str(v.dtype)] for v in leaves],
            ],
        },
    }


def _summary(*arrays) -> list:
    """Per array: its size, largest magnitude and three moments relative to it, rounded to
    nine digits (JSON floats): equal for one run's values up to round-off, different for
    another run's."""
    out = []
    for a in arrays:
        v = np.asarray(a, np.float64).ravel()
        scale = float(np.max(np.abs(v))) if v.size else 0.0
        if not np.isfinite(scale):
            out.append([int(v.size), "non-finite"])
            continue
        u = v / scale if scale > 0 else v
        w = np.cos(0.7071 * np.arange(v.size))  # fixed weights: the order of values counts
        moments = [float(np.sum(u)), float(np.sum(u * u)), float(np.sum(w * u))]
        out.append([int(v.size), float(f"{scale:.9g}"), *(round(m, 9) + 0.0 for m in moments)])
    return out


def _code_digest(code) -> str:
    """A digest of a function's byte code and constants (nested functions included)."""
    h = hashlib.sha256(code.co_code)
    for c in code.co_consts:
        h.update(_code_digest(c).encode() if hasattr(c, "co_code") else repr(c).encode())
    return h.hexdigest()[:16]


def interrupted(path, step, n_steps, trajectory) -> KeyboardInterrupt:
    """The ``KeyboardInterrupt`` a checkpointed run re-raises: it names the checkpoint and
    carries the frames so far (``.trajectory``) and the manifest's path (``.checkpoint``)."""
    err = KeyboardInterrupt(
        f"simulate interrupted at step {step} of {n_steps}; the state is saved in {path}; "
        "call simulate again with the same arguments and resume=True to continue (on any "
        "number of devices)."
    )
    err.trajectory, err.checkpoint = trajectory, path
    return err


def _atomic(path, write):
    d = os.path.dirname(path)
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def clear(directory):
    """Remove this module's files from ``directory`` (a fresh run starts)."""
    for pat in (MANIFEST, "state-*.npz", "frames-*.npz", ".tmp-*"):
        for f in glob.glob(os.path.join(directory, pat)):
            os.remove(f)


def write_segment(directory, index, leaves) -> str:
    """Write frame leaves ``[T_seg, ...]`` as segment ``index``; returns the file name."""
    name = f"frames-{index:06d}.npz"
    arrays = {f"leaf_{i}": np.asarray(v) for i, v in enumerate(leaves)}
    _atomic(os.path.join(directory, name), lambda f: np.savez(f, **arrays))
    return name


def write_state(directory, fingerprint, progress, u_prev, u_cur, segments):
    """Write the state and then the manifest that points at it (the commit point)."""
    name = f"state-{int(progress['step']):012d}.npz"
    _atomic(
        os.path.join(directory, name),
        lambda f: np.savez(f, u_prev=np.asarray(u_prev), u_cur=np.asarray(u_cur)),
    )
    manifest = {
        "format": FORMAT,
        "fingerprint": fingerprint,
        "progress": progress,
        "state": name,
        "segments": list(segments),
    }
    text = json.dumps(manifest, indent=1).encode()
    _atomic(os.path.join(directory, MANIFEST), lambda f: f.write(text))
    for old in glob.glob(os.path.join(directory, "state-*.npz")):
        if os.path.basename(old) != name:
            os.remove(old)
    return os.path.join(directory, MANIFEST)


def read(directory, fingerprint):
    """``(progress, u_prev, u_cur, [leaves per segment])`` or None if there is no manifest.

    Raises ``ValueError`` naming each fingerprint entry that differs from this run's, and
    naming the directory when its files cannot be read or do not fit together (a truncated,
    edited or foreign checkpoint).
    """
    path = os.path.join(directory, MANIFEST)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            man = json.load(f)
        fmt = man.get("format")
    except (OSError, ValueError, AttributeError) as e:
        raise _unreadable(directory, MANIFEST, e) from None
    if fmt != FORMAT:
        raise ValueError(
            f"simulate: {path} has format {fmt!r}, not {FORMAT!r}; "
            "use another checkpoint_dir or resume=False to start afresh."
        )
    old = man.get("fingerprint")
    if not isinstance(old, dict):
        raise _unreadable(directory, MANIFEST, KeyError("fingerprint"))
    diff = [_difference(k, old.get(k), v) for k, v in fingerprint.items() if old.get(k) != v]
    if diff:
        hint = (
            " (the float precision differs: JAX's x64 setting must be the one of the run that "
            "wrote the checkpoint)"
            if old.get("dtype") != fingerprint.get("dtype")
            else ""
        )
        raise ValueError(
            f"simulate: the checkpoint in {directory} is of another run ("
            + "; ".join(diff)
            + f"){hint}; call with the same arguments to resume, or "
            "resume=False to start afresh."
        )
    name = MANIFEST
    try:
        progress, name = man["progress"], man["state"]
        n_saves, status = int(progress["saves_done"]), int(progress["status"])
        int(progress["step"]), int(progress["failed"])
        with np.load(os.path.join(directory, name)) as z:
            u_prev, u_cur = z["u_prev"], z["u_cur"]
        segs = []
        for name in man["segments"]:
            with np.load(os.path.join(directory, name)) as z:
                segs.append([z[f"leaf_{i}"] for i in range(len(z.files))])
    except (OSError, KeyError, TypeError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise _unreadable(directory, name, e) from None
    shape = (fingerprint["n"], fingerprint["dim"])
    frames = sum(len(seg[0]) for seg in segs if seg)
    if u_prev.shape != shape or u_cur.shape != shape:
        problem = f"its state has shape {u_cur.shape}, not {shape}"
    elif status == 0 and not (np.isfinite(u_prev).all() and np.isfinite(u_cur).all()):
        problem = "its state is not finite although the run had not failed"
    elif frames != n_saves + 1 or any(len(v) != len(seg[0]) for seg in segs for v in seg):
        problem = f"its segments hold {frames} frames where {n_saves + 1} were saved"
    else:
        return progress, u_prev, u_cur, segs
    raise ValueError(
        f"simulate: the checkpoint in {directory} is inconsistent: {problem}; use "
        "resume=False to start afresh, or another checkpoint_dir."
    )


_DIFFERENT = {
    "loads": "loads: other boundary or body-force values",
    "initial": "initial: another u0 or v0",
    "observe": "observe: another function, or other outputs",
}


def _difference(key, old, new) -> str:
    text = f"{key}: checkpoint {old!r}, this call {new!r}"
    return _DIFFERENT[key] if key in _DIFFERENT else text


def _unreadable(directory, name, err) -> ValueError:
    return ValueError(
        f"simulate: the checkpoint in {directory} cannot be read ({name}: "
        f"{type(err).__name__}: {err}); it is truncated or was edited. Use resume=False to "
        "start afresh, or another checkpoint_dir."
    )
