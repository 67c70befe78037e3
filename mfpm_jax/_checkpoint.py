"""Checkpoints of a dynamic run: atomic ``.npz`` files and a JSON manifest.

A checkpoint directory holds

* ``manifest.json``: the run's fingerprint (particle count, dim, dt, step count, saved-frame
  spacing, chunk, scheme, material), progress (``saves_done``, ``step``, ``status``,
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
import json
import os
import tempfile

import numpy as np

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


def fingerprint(disc, t_end, dt, n_steps, save_every, chunk, res, material, observe) -> dict:
    """What a checkpoint must match to be resumed: the run's arguments after resolution.

    The cloud enters by its structure's and positions' digests. The device count and the
    boundary solver are not in it: they change the trajectory only at round-off, so a state
    written by ``mf.simulate`` on one device resumes on a mesh of any size and back.
    """
    return {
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
        "observe": observe is not None,
    }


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

    Raises ``ValueError`` naming each fingerprint entry that differs from this run's.
    """
    path = os.path.join(directory, MANIFEST)
    if not os.path.exists(path):
        return None
    with open(path) as f:
        man = json.load(f)
    if man.get("format") != FORMAT:
        raise ValueError(
            f"simulate: {path} has format {man.get('format')!r}, not {FORMAT!r}; "
            "use another checkpoint_dir or resume=False to start afresh."
        )
    old = man["fingerprint"]
    diff = [
        f"{k}: checkpoint {old.get(k)!r}, this call {v!r}"
        for k, v in fingerprint.items()
        if old.get(k) != v
    ]
    if diff:
        raise ValueError(
            f"simulate: the checkpoint in {directory} is of another run ("
            + "; ".join(diff)
            + "); call with the same arguments to resume, or "
            "resume=False to start afresh."
        )
    with np.load(os.path.join(directory, man["state"])) as z:
        u_prev, u_cur = z["u_prev"], z["u_cur"]
    segs = []
    for name in man["segments"]:
        with np.load(os.path.join(directory, name)) as z:
            segs.append([z[f"leaf_{i}"] for i in range(len(z.files))])
    return man["progress"], u_prev, u_cur, segs
