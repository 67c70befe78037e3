"""Sharded dynamics (mf.shard, mf.simulate_sharded) against the single-device mf.simulate.

JAX reads the forced host device count once, at start-up, so every body runs in a fresh
Python process with ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` and reports its
measurements as one JSON line; the assertions are made here.
"""

import json
import os
import pathlib
import socket
import subprocess
import sys
import textwrap

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

PRELUDE = """
import json
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh
import mfpm_jax as mf
import sys
sys.path.insert(0, "tests")
from helpers import stop_after

def mesh(n):
    return Mesh(np.array(jax.devices()[:n]), ("p",))

def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / np.abs(b).max())

def traction_bar():
    return mf.discretize(mf.scenes.impulse_bar(n=150).problem, k=9, weights="kernel")

def displacement_bar():
    p = mf.scenes.impulse_bar(n=150).problem
    pull = lambda x, t: jnp.zeros_like(x).at[:, 0].set(0.01 * jnp.sin(4.0 * t))
    bcs = {1: mf.Displacement(0.0), 2: mf.Displacement(0.0), 3: mf.Displacement(pull)}
    return mf.discretize(mf.Problem(p.cloud, p.material, bcs), k=9, weights="kernel")

def bar_u0(x):
    return jnp.stack([0.01 * jnp.sin(np.pi * x[:, 0]) * x[:, 1], 0 * x[:, 0]], axis=1)

def annulus():
    return mf.discretize(mf.scenes.annulus(n=300).problem, k=13, weights="kernel")

def interior_bar():  # traction boundaries, K_BB particle-local: recovered on each shard
    p = mf.scenes.impulse_bar(n=150).problem
    return mf.discretize(p, k=9, weights="kernel", boundary_stencils="interior")

def annulus_v0(x):
    from mfpm_jax.scenes import exact
    return exact.annulus_velocity(x, 0.0)

def uneven(disc, n_parts):
    # blocks of very different sizes: cuts at x-quantiles 0.1, 0.35, 0.55 (P = 4)
    x = np.asarray(disc.points)[:, 0]
    cuts = np.quantile(x, [0.1, 0.35, 0.55][: n_parts - 1])
    return np.searchsorted(cuts, x, side="right")
"""


def _xla_flags(devices: int) -> str:
    # the suite's own flags (tests/conftest.py) plus the host device count
    own = os.environ.get("XLA_FLAGS", "")
    return f"{own} --xla_force_host_platform_device_count={devices}".strip()


def run_body(body: str, devices: int = 4, timeout: int = 600, env_extra=None) -> dict:
    env = dict(
        os.environ,
        XLA_FLAGS=_xla_flags(devices),
        PYTHONPATH=str(ROOT),
        JAX_PLATFORMS="cpu",
    )
    env.update(env_extra or {})
    code = PRELUDE + textwrap.dedent(body)
    out = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert out.returncode == 0, out.stderr[-4000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


# Each scene runs undamped and with the default Caughey damping; the device counts rotate so
# that P = 2, 3 and 4 each meet traction and displacement boundaries, and one run uses a
# partition with blocks of very different sizes.
CASES = {
    "traction_bar": ("traction_bar()", "None", "{'u0': bar_u0}", [(3, "rcb"), (4, "uneven")]),
    "displacement_bar": ("displacement_bar()", "None", "{'u0': bar_u0}", [(4, "rcb"), (2, "rcb")]),
    "annulus": ("annulus()", "None", "{'v0': annulus_v0}", [(2, "rcb"), (3, "uneven")]),
    "interior_bar": ("interior_bar()", "None", "{'u0': bar_u0}", [(2, "rcb"), (3, "uneven")]),
}


# Only the traction bar (the all-gather recovery, P = 3 and uneven P = 4) runs by default;
# the other scenes and the heavier checks below are `slow` (python -m pytest -m slow).
SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    "case", [c if c == "traction_bar" else pytest.param(c, marks=SLOW) for c in sorted(CASES)]
)
def test_sharded_equals_single_device(case):
    make, _, kwargs, runs = CASES[case]
    out = run_body(f"""
        disc = {make}
        kw = {kwargs}
        res = {{}}
        for stab, (n_parts, part) in zip((None, "caughey"), {runs!r}):
            dt = 0.9 * mf.critical_dt(disc, stabilization=stab)
            ref = mf.simulate(disc, 100 * dt, dt=dt, save_every=7, stabilization=stab, **kw)
            owner = uneven(disc, n_parts) if part == "uneven" else None
            sh = mf.shard(disc, mesh(n_parts), owner=owner)
            if owner is None:  # the public path: simulate(mesh=) partitions by itself
                tr = mf.simulate(disc, 100 * dt, dt=dt, save_every=7, stabilization=stab,
                                 mesh=mesh(n_parts), **kw)
            else:
                tr = mf.simulate_sharded(sh, 100 * dt, dt=dt, save_every=7,
                                         stabilization=stab, **kw)
            res[str(stab)] = {{"P": n_parts, "rel": rel(tr.displacement, ref.displacement),
                              "times": rel(tr.times[1:], ref.times[1:]),
                              "n_frames": [len(tr.times), len(ref.times)],
                              "n_steps": tr.n_steps, "sizes": sh.n_interior.tolist(),
                              "moved": float(np.abs(np.asarray(ref.displacement[-1])).max()),
                              "result": int(tr.result)}}
        print(json.dumps(res))
    """)
    assert set(out) == {"None", "caughey"}
    for stab, r in out.items():
        assert r["n_steps"] >= 100 and r["n_frames"][0] == r["n_frames"][1] == 16, r
        assert r["result"] == 0 and r["moved"] > 1e-4, r  # the run did something
        assert r["rel"] <= 1e-12, (stab, r)
        assert r["times"] <= 1e-14, (stab, r)
    sizes = [r["sizes"] for r in out.values()]
    if any(p == "uneven" for _, p in CASES[case][3]):
        assert any(max(s) > 1.5 * min(s) for s in sizes), sizes


@SLOW
def test_gradients_through_sharded_rollout_match_single_device():
    out = run_body("""
        disc = traction_bar()
        dt = 0.9 * mf.critical_dt(disc)
        x = disc.points
        u0 = bar_u0(x)

        def loss(simulate, E, u0):
            mat = mf.Material(E=E, nu=0.0, rho=100.0)
            tr = simulate(disc, 40 * dt, dt=dt, save_every=10, material=mat, u0=u0)
            return jnp.sum(tr.displacement ** 2)

        sharded = lambda d, *a, **k: mf.simulate(d, *a, mesh=mesh(3), **k)  # API.md: mesh=
        g1 = jax.grad(lambda E, u: loss(mf.simulate, E, u), argnums=(0, 1))(100.0, u0)
        g3 = jax.grad(lambda E, u: loss(sharded, E, u), argnums=(0, 1))(100.0, u0)
        interior = disc.plan.interior
        print(json.dumps({"E": rel(g3[0], g1[0]), "gE": float(g1[0]),
                          "u0": rel(g3[1][interior], g1[1][interior]),
                          "gu0": float(np.abs(np.asarray(g1[1])).max())}))
    """)
    assert abs(out["gE"]) > 0 and out["gu0"] > 0, out
    assert out["E"] <= 1e-10 and out["u0"] <= 1e-10, out


def test_compiled_step_gathers_no_state_sized_array():
    out = run_body("""
        import re
        from mfpm_jax._shard_run import compiled_chunk
        pat = re.compile(r"= (\\w+)\\[([0-9,]*)\\][^=]* (all-gather|collective-permute|"
                         r"all-reduce|all-to-all|reduce-scatter)(-start)?\\(")
        res = {}
        for name, disc in (("traction", traction_bar()), ("displacement", displacement_bar())):
            sh = mf.shard(disc, mesh(4))
            comp, _ = compiled_chunk(sh, 0.9 * mf.critical_dt(disc), stabilization="caughey")
            ops = []
            for line in comp.as_text().splitlines():
                m = pat.search(line)
                if m:
                    n = int(np.prod([int(v) for v in m.group(2).split(",") if v]))
                    ops.append([m.group(3), n])
            res[name] = {"ops": ops, "state": sh.P * sh.nI * disc.dim,
                         "boundary": sh.P * sh.nB * disc.dim, "block": sh.nI * disc.dim}
        print(json.dumps(res))
    """)
    for name, r in out.items():
        kinds = {op for op, _ in r["ops"]}
        assert "collective-permute" in kinds, r  # the halo exchange is there
        for op, n in r["ops"]:
            if op == "all-gather":  # only the boundary residual of a traction K_BB solve
                assert name == "traction" and n == r["boundary"] < r["state"], r
            elif op == "collective-permute":
                assert n < r["block"] / 2, r  # a halo, not a block
            else:
                assert n == 1, r  # the once-per-chunk blow-up flags
    assert any(op == "all-gather" for op, _ in out["traction"]["ops"])


def test_sharded_gmres_boundary_recovery_equals_single_device():
    # boundary_solver="gmres" on a mesh: every shard solves the whole K_BB by GMRES from the
    # all-gathered residual; "auto" switches to it when the dense rows exceed the byte bound
    out = run_body("""
        import re
        from mfpm_jax import _shard_run
        disc = traction_bar()
        dt = 0.9 * mf.critical_dt(disc)
        kw = dict(dt=dt, save_every=7, u0=bar_u0)
        one = mf.simulate(disc, 100 * dt, boundary_solver="gmres", **kw)
        dense = mf.simulate(disc, 100 * dt, **kw)
        sh = mf.shard(disc, mesh(3))
        auto_before = _shard_run.shard_boundary_method(sh)
        _shard_run.SHARD_DENSE_BB_BYTES = 0
        auto_after = _shard_run.shard_boundary_method(sh)
        tr = mf.simulate(disc, 100 * dt, mesh=mesh(3), **kw)  # "auto", now GMRES
        comp, _ = _shard_run.compiled_chunk(sh, dt, boundary_solver="gmres")
        gathers = [int(np.prod([int(v) for v in m.group(1).split(",") if v]))
                   for m in re.finditer(r"= \\w+\\[([0-9,]*)\\][^=\\n]* all-gather(-start)?\\(",
                                        comp.as_text())]
        print(json.dumps({"rel": rel(tr.displacement, one.displacement),
                          "rel_dense": rel(tr.displacement, dense.displacement),
                          "result": int(tr.result), "auto": [auto_before, auto_after],
                          "gathers": gathers, "boundary": sh.P * sh.nB * disc.dim,
                          "state": sh.P * sh.nI * disc.dim}))
    """)
    assert out["auto"] == ["dense", "gmres"], out
    assert out["result"] == 0 and out["rel"] <= 1e-12 and out["rel_dense"] <= 1e-11, out
    # boundary-sized gathers only: the residual, and in the damped step the residual with the
    # previous boundary values that warm-start GMRES (one gather, twice the size)
    b = out["boundary"]
    assert set(out["gathers"]) == {b, 2 * b} and out["state"] not in (b, 2 * b), out


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


DISTRIBUTED = """
import os
process_id, port = int(os.environ["MFPM_PROCESS"]), int(os.environ["MFPM_PORT"])
if process_id >= 0:
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                               process_id=process_id, initialization_timeout=60)
disc = traction_bar()
dt = 0.9 * mf.critical_dt(disc)
devices = jax.devices()
tr = mf.simulate_sharded(disc, 100 * dt, dt=dt, save_every=25, mesh=Mesh(np.array(devices), ("p",)),
                         u0=bar_u0)
np.save(os.environ["MFPM_OUT"], np.asarray(tr.displacement))
print(json.dumps({"processes": jax.process_count(), "devices": len(devices),
                  "local": len(jax.local_devices())}))
if process_id >= 0:
    jax.distributed.shutdown()
"""


@SLOW
def test_two_processes_equal_one_process(tmp_path):
    port = _free_port()
    env = lambda pid, devices, name: dict(
        os.environ,
        PYTHONPATH=str(ROOT),
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=_xla_flags(devices),
        MFPM_PROCESS=str(pid),
        MFPM_PORT=str(port),
        MFPM_OUT=str(tmp_path / name),
    )
    code = PRELUDE + DISTRIBUTED
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code],
            cwd=ROOT,
            env=env(i, 2, f"p{i}.npy"),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    one = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env=env(-1, 4, "one.npy"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    outs = []
    for p in procs:
        try:
            o, e = p.communicate(timeout=300)
        finally:
            p.kill()
        assert p.returncode == 0, e[-4000:]
        outs.append(json.loads(o.strip().splitlines()[-1]))
    assert one.returncode == 0, one.stderr[-4000:]
    assert all(o == {"processes": 2, "devices": 4, "local": 2} for o in outs), outs
    import numpy as np

    ref = np.load(tmp_path / "one.npy")
    assert np.abs(ref[-1]).max() > 1e-4
    for i in range(2):
        u = np.load(tmp_path / f"p{i}.npy")
        assert u.shape == ref.shape
        assert np.abs(u - ref).max() <= 1e-12 * np.abs(ref).max()


def test_bad_mesh_and_owner_name_the_argument():
    out = run_body("""
        disc = traction_bar()
        msgs = {}
        two = Mesh(np.array(jax.devices()[:4]).reshape(2, 2), ("a", "b"))
        for name, call in (("axes", lambda: mf.shard(disc, two)),
                           ("owner", lambda: mf.shard(disc, mesh(2), owner=np.zeros(3, int))),
                           ("empty", lambda: mf.shard(disc, mesh(3), owner=np.zeros(disc.n, int))),
                           ("mesh", lambda: mf.simulate_sharded(disc, 1.0)),
                           ("hyper", lambda: mf.simulate_sharded(disc, 1.0, mesh=mesh(2),
                                                                 stabilization="hyperviscosity"))):
            try:
                call()
                msgs[name] = None
            except ValueError as e:
                msgs[name] = str(e)
        print(json.dumps(msgs))
    """)
    assert "exactly one axis" in out["axes"]
    assert "`owner`" in out["owner"] and "shape" in out["owner"]
    assert "own no particle" in out["empty"]
    assert "`mesh=" in out["mesh"]
    assert "hyperviscosity" in out["hyper"]


@SLOW
def test_state_round_trips_through_particle_order_across_device_counts():
    out = run_body("""
        from mfpm_jax._shard_run import state_from_particles, state_to_particles
        disc = traction_bar()
        rng = np.random.default_rng(0)
        nI, nB = len(disc.plan.interior), disc.n - len(disc.plan.interior)
        saved = {"s_prev": rng.standard_normal((nI, 2)), "s_cur": rng.standard_normal((nI, 2)),
                 "sB_prev": rng.standard_normal((nB, 2)), "status": 0, "failed": -1, "step": 37}
        sh4 = mf.shard(disc, mesh(4))
        sh2 = mf.shard(disc, mesh(2), owner=uneven(disc, 2))
        st4 = state_from_particles(sh4, saved)
        mid = state_to_particles(sh4, st4)
        st2 = state_from_particles(sh2, mid)
        back = state_to_particles(sh2, st2)
        err = max(float(np.abs(b[k] - saved[k]).max()) for b in (mid, back)
                  for k in ("s_prev", "s_cur", "sB_prev"))
        pad = np.asarray(st4.s_cur).reshape(4, sh4.nI, 2)[~sh4.tables["I_valid"]]
        print(json.dumps({"err": err, "ints": [back[k] for k in ("status", "failed", "step")],
                          "devices": len(st4.s_cur.sharding.device_set),
                          "shape4": list(st4.s_cur.shape), "shape2": list(st2.s_cur.shape),
                          "pad": float(np.abs(pad).max(initial=0.0)),
                          "n_pad": int(pad.shape[0])}))
    """)
    assert out["err"] == 0.0 and out["ints"] == [0, -1, 37], out
    assert out["devices"] == 4 and out["shape4"] != out["shape2"], out
    assert out["pad"] == 0.0, out


def test_checkpoint_on_one_device_count_resumes_on_another(tmp_path):
    # a sharded run stopped after 3 chunks resumes bit-identically on the same mesh, and to
    # round-off on 2 devices and on one device (mf.simulate); a single-device checkpoint
    # resumes on a mesh. Caughey damping: the state carries boundary values too.
    out = run_body(f"""
        import pathlib
        disc = traction_bar()
        dt = 0.9 * mf.critical_dt(disc)
        kw = dict(dt=dt, save_every=2, chunk=5, u0=bar_u0)
        t_end = 103 * dt  # 51 frames in 11 chunks, then a tail step
        ref = mf.simulate(disc, t_end, mesh=mesh(3), **kw)
        one = mf.simulate(disc, t_end, **kw)

        def interrupted(d, **extra):
            try:
                mf.simulate(disc, t_end, checkpoint_dir=d, progress=stop_after(3), **kw, **extra)
            except KeyboardInterrupt as err:
                return len(err.trajectory.times), str(err)
            raise AssertionError("not interrupted")

        res = {{}}
        base = pathlib.Path({str(tmp_path)!r})
        for name, first, second in (("same", 3, 3), ("fewer", 3, 2), ("to_one", 3, 1),
                                    ("from_one", 1, 4)):
            d = base / name
            first_kw = dict(mesh=mesh(first)) if first > 1 else {{}}
            n_frames, msg = interrupted(d, **first_kw)
            second_kw = dict(mesh=mesh(second)) if second > 1 else {{}}
            got = mf.simulate(disc, t_end, checkpoint_dir=d, resume=True, **kw, **second_kw)
            target = ref if second > 1 else one
            res[name] = {{"frames_at_stop": n_frames, "msg": "resume=True" in msg,
                         "rel": rel(got.displacement, target.displacement),
                         "times": rel(got.times, target.times), "n": len(got.times),
                         "result": int(got.result)}}
        res["ref_frames"] = len(ref.times)
        res["scale"] = float(np.abs(np.asarray(ref.displacement)).max())
        print(json.dumps(res))
    """)
    assert out["ref_frames"] == 53 and out["scale"] > 1e-4, out
    for name in ("same", "fewer", "to_one", "from_one"):
        r = out[name]
        assert r["frames_at_stop"] == 16 and r["msg"], (name, r)  # 1 + 3 chunks of 5
        assert r["n"] == 53 and r["times"] == 0.0 and r["result"] == 0, (name, r)
        assert r["rel"] <= (0.0 if name == "same" else 1e-12), (name, r)
