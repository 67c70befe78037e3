"""The ``mfpm-jax`` command line: exit codes, one-line messages, outputs, blow-up, bench.

Most cases stop at the checks made before any computation, or run a stand-in scene, so they
cost nothing; two run real scenes at small sizes (a Kirsch plate and a bar that blows up).
"""

import errno
import json
import os
import types

import numpy as np
import pytest
from helpers import API_KEYS

import mfpm_jax as mf
from mfpm_jax import _cli
from mfpm_jax._cli import main


@pytest.fixture(autouse=True)
def _no_persistent_cache(monkeypatch):
    # the CLI would point this test process's JAX at the user's cache directory
    monkeypatch.setenv("MFPM_JAX_NO_CACHE", "1")


def _one_line_error(capsys, phrase):
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("mfpm-jax: ") and phrase in err, err


def _fake_report(n=4):
    from mfpm_jax.scenes import Report

    disc = types.SimpleNamespace(points=np.arange(2.0 * n).reshape(n, 2), dim=2, n=n)
    sol = types.SimpleNamespace(displacement=np.ones((n, 2)), stress=np.ones((n, 2, 2)))
    return Report(
        "kirsch",
        2,
        n,
        3,
        "kernel",
        {"sif_error": 0.25},
        {"sif": 2.25},
        {"solve": 0.1},
        None,
        0,
        True,
        None,
        {"K": 3},
        disc,
        sol,
    )


@pytest.fixture
def fake_kirsch(monkeypatch):
    """Replace the Kirsch scene by one whose run() records its options and returns a report."""
    calls = []

    def kirsch(n=4000, layout=None, jitter=0.0, seed=0):
        def run(**opts):
            calls.append(opts)
            if "raise" in calls[0]:
                raise calls[0]["raise"]
            return _fake_report()

        return types.SimpleNamespace(name="kirsch", run=run)

    monkeypatch.setattr(mf.scenes, "kirsch", kirsch)
    return calls


BAD = [
    (["nosuch"], "unknown scene 'nosuch'"),
    (["kirsch", "--plot", "{file}/x.png"], "is a file, not a directory"),
    (["kirsch", "--vtk", "{tmp}/missing/x.vtu"], "does not exist"),
    (["kirsch", "--json", "{tmp}"], "must end in .json"),
    (["kirsch", "--vtk", "{tmp}/x.png"], "must end in .vtu"),
    (["kirsch", "--n", "100000000"], "GiB, more than the memory available now"),
    (["lame_sphere", "--max-memory", "0.5"], "more than the --max-memory limit"),
    (["kirsch", "--max-memory", "0"], "give a size in GB > 0"),
    (["kirsch", "--dt", "0.1"], "--dt applies to the dynamic scenes"),
    (["kirsch", "--boundary-solver", "gmres"], "--boundary-solver applies to the dynamic scenes"),
    (["impulse_bar", "--t-end", "nan"], "--t-end nan: give a finite number"),
    (["kirsch", "--n", "1"], "at least 2 particles"),
]


@pytest.mark.parametrize("argv,phrase", BAD)
def test_bad_arguments_exit_2_with_one_line_before_any_work(
    argv, phrase, tmp_path, capsys, monkeypatch
):
    (tmp_path / "afile").write_text("")
    argv = [a.format(tmp=tmp_path, file=tmp_path / "afile") for a in argv]
    # nothing may be computed: a scene run here fails the test
    monkeypatch.setattr(_cli, "_run", lambda args: pytest.fail("ran despite bad input"))
    assert main(argv) == 2
    _one_line_error(capsys, phrase)


def test_memory_check_admits_what_the_direct_solver_fits(capsys, monkeypatch):
    # Kirsch at 200k particles (order 4, k = 37) peaks at about 5 GB with PARDISO's
    # mixed-precision LU (benchmarks/README.md, "CLI memory estimate"): 12 GB available must
    # admit it; with SuperLU, whose fill needs far more, the same run is refused up front.
    from mfpm_jax import _checks, _linsolve

    monkeypatch.setattr(_checks, "available_memory", lambda: 12e9)
    ran = []
    monkeypatch.setattr(_cli, "_run", lambda args: ran.append(args.n) or 0)
    had_pardiso = _linsolve.available("pardiso")
    if had_pardiso:
        assert main(["kirsch", "--n", "200000"]) == 0 and ran == [200000]
    monkeypatch.setenv(_linsolve.ENV, "superlu")
    assert main(["kirsch", "--n", "200000"]) == 2
    assert "more than the memory available now" in capsys.readouterr().err
    assert ran == ([200000] if had_pardiso else [])  # the refused run did not start


@pytest.mark.parametrize("flag,module", [("--vtk", "meshio"), ("--plot", "matplotlib")])
def test_missing_extra_is_refused_before_the_run(flag, module, tmp_path, capsys, monkeypatch):
    find_spec = _cli.importlib.util.find_spec
    monkeypatch.setattr(
        _cli.importlib.util,
        "find_spec",
        lambda name, *a: None if name == module else find_spec(name, *a),
    )
    monkeypatch.setattr(_cli, "_run", lambda args: pytest.fail("ran despite a missing extra"))
    suffix = ".vtu" if flag == "--vtk" else ".png"
    assert main(["kirsch", flag, str(tmp_path / f"out{suffix}")]) == 2
    _one_line_error(capsys, f"{flag} needs {module}, which is not installed")


def test_order_is_passed_only_when_given(fake_kirsch, capsys):
    assert main(["kirsch", "--order", "3"]) == 0
    assert main(["kirsch"]) == 0
    assert fake_kirsch[0]["order"] == 3
    assert fake_kirsch[1]["order"] is None  # Scene.run drops None: the scene's default
    assert "sif_error" in capsys.readouterr().out


def test_boundary_solver_reaches_simulate(capsys, monkeypatch):
    from mfpm_jax._condense import BOUNDARY_SOLVERS
    from mfpm_jax.scenes import _base

    assert _cli.BOUNDARY_SOLVERS == BOUNDARY_SOLVERS
    seen = []

    def simulate(disc, t_end, **kw):
        seen.append(kw["boundary_solver"])
        raise ValueError("stand-in simulate: stop here")

    monkeypatch.setattr(_base, "simulate", simulate)
    assert main(["impulse_bar", "--n", "60", "--boundary-solver", "gmres"]) == 2
    _one_line_error(capsys, "stand-in simulate")
    assert main(["impulse_bar", "--n", "60"]) == 2
    assert seen == ["gmres", "auto"]


def test_ctrl_c_exits_130_with_one_line(fake_kirsch, capsys):
    fake_kirsch.append({"raise": KeyboardInterrupt()})
    assert main(["kirsch"]) == 130
    _one_line_error(capsys, "interrupted")


def test_ctrl_c_in_a_dynamic_run_keeps_its_checkpoint_and_resume_continues(
    tmp_path, capsys, monkeypatch
):
    from mfpm_jax import _driver

    bar, calls = _driver._bar, []

    def interrupt_at_the_second_chunk(*a):  # the progress bar runs after each chunk
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return bar(*a)

    ck, out, fresh = tmp_path / "ck", tmp_path / "run.json", tmp_path / "fresh.json"
    argv = ["impulse_bar", "--n", "150", "--t-end", "20", "--checkpoint", str(ck)]
    monkeypatch.setattr(_driver, "_bar", interrupt_at_the_second_chunk)
    assert main(argv + ["--json", str(out)]) == 130
    err = capsys.readouterr().err
    last = err.splitlines()[-1]  # after the progress bar, a line of its own
    assert "Traceback" not in err and last.startswith("mfpm-jax: interrupted"), err
    assert f"saved in {ck}; run the same command with --resume" in last, last
    assert (ck / "manifest.json").exists() and not out.exists()
    monkeypatch.setattr(_driver, "_bar", bar)
    assert main(argv + ["--json", str(out), "--resume"]) == 0
    assert main(["impulse_bar", "--n", "150", "--t-end", "20", "--json", str(fresh)]) == 0
    resumed, plain = json.loads(out.read_text()), json.loads(fresh.read_text())
    assert resumed["errors"] == plain["errors"]  # the same run, continued
    capsys.readouterr()
    assert main(["kirsch", "--checkpoint", str(ck)]) == 2  # a static scene has no steps
    _one_line_error(capsys, "--checkpoint applies to the dynamic scenes")


def test_value_error_from_the_scene_is_one_line(fake_kirsch, capsys):
    fake_kirsch.append({"raise": ValueError("discretize: `k` = 1; use k >= 6.")})
    assert main(["kirsch"]) == 2
    _one_line_error(capsys, "use k >= 6")


def test_interrupt_while_plotting_keeps_the_json(fake_kirsch, tmp_path, capsys, monkeypatch):
    def interrupted(*a):
        raise KeyboardInterrupt

    monkeypatch.setattr(mf.plot, "plot_scene", interrupted)
    out, png = tmp_path / "rep.json", tmp_path / "fig.png"
    assert main(["kirsch", "--json", str(out), "--plot", str(png)]) == 130
    assert json.loads(out.read_text())["errors"] == {"sif_error": 0.25}
    assert not png.exists()
    _one_line_error(capsys, "interrupted")


def test_full_disk_on_stdout_is_one_line(fake_kirsch, capsys, monkeypatch):
    with open("/dev/full", "w") as full:
        monkeypatch.setattr("sys.stdout", full)
        assert main(["kirsch", "--json"]) == 2
    _one_line_error(capsys, "the disk is full")


def test_full_disk_while_writing_vtu_keeps_the_old_file(fake_kirsch, tmp_path, capsys, monkeypatch):
    import meshio

    def write_half(self, path, file_format=None):
        with open(path, "wb") as fh:
            fh.write(b"<VTKFile partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(meshio.Mesh, "write", write_half)
    vtu = tmp_path / "out.vtu"
    vtu.write_text("old")
    assert main(["kirsch", "--vtk", str(vtu)]) == 2
    _one_line_error(capsys, "the disk is full")
    assert vtu.read_text() == "old"
    assert sorted(os.listdir(tmp_path)) == ["out.vtu"]  # no temporary file left behind


def test_kirsch_writes_json_vtu_and_png(tmp_path, capsys):
    import meshio

    out, vtu, png = tmp_path / "r.json", tmp_path / "r.vtu", tmp_path / "r.png"
    assert (
        main(["kirsch", "--n", "300", "--json", str(out), "--vtk", str(vtu), "--plot", str(png)])
        == 0
    )
    rep = json.loads(out.read_text())
    assert set(API_KEYS) <= set(rep)
    assert set(rep["errors"]) >= {"sif_error", "displacement_l2", "stress_l2"}
    assert 0 < rep["errors"]["sif_error"] < 0.2
    mesh = meshio.read(vtu)
    assert mesh.point_data["stress"].shape == (rep["n_particles"], 9)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "sif_error" in capsys.readouterr().out


def test_dynamic_blow_up_exits_1_and_writes_the_last_good_frame(tmp_path, capsys):
    import meshio

    vtu = tmp_path / "bar.vtu"
    argv = [
        "impulse_bar",
        "--n",
        "150",
        "--jitter",
        "0.3",
        "--k",
        "9",
        "--stabilization",
        "none",
        "--t-end",
        "2",
        "--json",
        "--vtk",
        str(vtu),
    ]
    assert main(argv) == 1
    cap = capsys.readouterr()
    rep = json.loads(cap.out)
    assert rep["stable"] is False
    assert "mfpm-jax: blow-up at step " in cap.err and "Traceback" not in cap.err
    # simulate's pre-run growth check saw it coming, and says so in one line
    warned = [ln for ln in cap.err.splitlines() if ln.startswith("mfpm-jax: warning: simulate:")]
    assert len(warned) == 1 and "expect blow-up" in warned[0]
    mesh = meshio.read(vtu)
    u = mesh.point_data["displacement"]
    assert u.shape == (rep["n_particles"], 3) and np.isfinite(u).all() and np.abs(u).max() > 0
    assert np.isfinite(mesh.point_data["stress"]).all()


def test_help_describes_every_flag(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for action in _cli._parser()._actions:
        assert action.help, f"{action.option_strings or action.dest} has no --help text"
    assert "--order P" in out and "--max-memory GB" in out
