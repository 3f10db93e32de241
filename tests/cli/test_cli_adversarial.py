"""Adversarial use of the main CLI: bad outputs, corrupt run directories, files that
validate but used to crash ``run``, and ``kill -9`` of ``run`` at seeded random moments.

Every failure must be one line on stderr, exit status 2, no traceback, and (for ``run``)
come before anything is simulated; every directory is either complete and hash-verified
or visibly incomplete.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from servofunnel.cli.main import main
from servofunnel.experiments import runs
from servofunnel.sim.files import check_complete, manifest_files

SHORT = ["--set", "duration=0.3"]


def _cli(args, capsys):
    try:
        code = main([str(a) for a in args])
    except SystemExit as exc:  # argparse errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def _one_line(err: str) -> None:
    assert err.count("\n") == 1, err
    assert err.startswith("servofunnel: error:") and "Traceback" not in err


@pytest.fixture
def no_simulation(monkeypatch):
    """Fail loudly if anything is simulated (errors must come before the work)."""

    from servofunnel.sim.simulator import Simulator

    def boom(self, *a, **k):
        raise AssertionError("simulated although the input was refused")

    monkeypatch.setattr(Simulator, "run", boom)


# ------------------------------------------------------------------ --out policy


def test_out_empty_string_is_refused(capsys, no_simulation, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, _, err = _cli(["run", "ffw_P5_1kHz", "--out", "", *SHORT], capsys)
    assert code == 2 and "--out: must name a directory" in err
    _one_line(err)
    assert os.listdir(tmp_path) == []  # nothing written into the current directory


@pytest.mark.parametrize(
    ("make", "needle"),
    [
        (lambda d: (d / "f").write_text("x") and d / "f", "exists and is not a directory"),
        (lambda d: (d / "f").write_text("x") and d / "f" / "sub", "is a file, not a directory"),
        (lambda d: Path("/dev/full"), "exists and is not a directory"),
        (lambda d: Path("/dev/full/run"), "is a file, not a directory"),
        (lambda d: (d / "r" / "run.json").mkdir(parents=True) or d / "r", "run.json is a dir"),
        (lambda d: (d / "r" / "figure.png").mkdir(parents=True) or d / "r", "figure.png is a"),
        (
            lambda d: (d / "u").mkdir() or ((d / "u" / "notes.txt").write_text("m") and d / "u"),
            "not a run directory (holds notes.txt)",
        ),
    ],
    ids=[
        "file",
        "under-file",
        "dev-full",
        "under-dev-full",
        "run-json-dir",
        "figure-dir",
        "foreign-dir",
    ],
)
def test_bad_out_is_one_line_before_the_simulation(make, needle, tmp_path, capsys, no_simulation):
    out = make(tmp_path)
    code, _, err = _cli(["run", "ffw_P5_1kHz", "--out", out, *SHORT], capsys)
    assert code == 2 and needle in err
    _one_line(err)


def test_unwritable_out_is_one_line(tmp_path, capsys, no_simulation, monkeypatch):
    """A read-only place (as root, permissions do not bite: the failing write is forced)."""
    real = runs.atomic_writer

    def refuse(path, *a, **k):
        if ".probe" in str(path):
            raise PermissionError(13, "Permission denied", str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(runs, "atomic_writer", refuse)
    code, _, err = _cli(["run", "ffw_P5_1kHz", "--out", tmp_path / "x", *SHORT], capsys)
    assert code == 2 and "cannot write in" in err and "Permission denied" in err
    _one_line(err)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_read_only_directory_is_refused(tmp_path, capsys, no_simulation):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        code, _, err = _cli(["run", "ffw_P5_1kHz", "--out", ro / "x", *SHORT], capsys)
    finally:
        ro.chmod(0o755)
    assert code == 2 and "cannot write" in err


def test_rerun_replaces_the_previous_run_and_lists_only_its_files(tmp_path, capsys):
    out = tmp_path / "run"
    code, _, _ = _cli(["run", "ffw_P5_1kHz", "--out", out, *SHORT], capsys)
    assert code == 0 and (out / "figure.png").exists()
    first = json.loads((out / "run.json").read_text())
    code, _, _ = _cli(
        ["run", "ffw_P5_1kHz", "--out", out, "--no-figure", "--set", "duration=0.2"], capsys
    )
    assert code == 0
    assert sorted(os.listdir(out)) == ["_COMPLETE", "run.json", "timeseries.parquet"]
    assert sorted(manifest_files(out)) == ["run.json", "timeseries.parquet"]
    assert check_complete(out) is None
    second = json.loads((out / "run.json").read_text())
    assert first["n_samples"] == 301 and second["n_samples"] == 201
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # no staging left


def test_an_empty_directory_is_a_valid_out(tmp_path, capsys):
    (tmp_path / "e").mkdir()
    code, _, _ = _cli(
        ["run", "ffw_P5_1kHz", "--out", tmp_path / "e", "--no-figure", *SHORT], capsys
    )
    assert code == 0 and check_complete(tmp_path / "e") is None


# ------------------------------------------------ files that validate but crashed run

CRASHERS = [
    (["--set", "rate=1e-300"], "rate: rate x duration"),
    (["--set", "bench.cutoff_hz=600"], "bench.cutoff_hz: must be below the Nyquist"),
    (["--set", "bench.I1=1e-300"], "bench.I1: no valid bench"),
    (
        [
            "--set",
            "controller.feedforward.mode='table'",
            "--set",
            "controller.feedforward.tol=1e-300",
        ],
        "controller.feedforward: the lookup table cannot be solved",
    ),
    (["--set", "rate=1e6", "--set", "duration=3600"], "duration: rate x duration = 3600000001"),
]


@pytest.mark.parametrize(("sets", "needle"), CRASHERS, ids=[c[1][:20] for c in CRASHERS])
def test_validate_rejects_what_run_rejects(sets, needle, tmp_path, capsys, no_simulation):
    code_v, _, err_v = _cli(["validate", "combined_P6_1kHz", "--quiet", *sets], capsys)
    code_r, _, err_r = _cli(["run", "combined_P6_1kHz", "--out", tmp_path / "o", *sets], capsys)
    assert code_v == code_r == 2
    assert needle in err_v and err_v == err_r
    _one_line(err_v)
    assert not (tmp_path / "o").exists()


def test_constant_reference_no_rest_state_fits(tmp_path, capsys, no_simulation):
    f = tmp_path / "c.toml"
    f.write_text(
        'rate = 1000.0\nduration = 1.0\n[reference]\ntype = "constant"\n'
        "value = 1e300\n[controller.feedforward]\nf_act = 0.08\n"
    )
    for cmd in (["validate", f, "--quiet"], ["run", f, "--out", tmp_path / "o"]):
        code, _, err = _cli(cmd, capsys)
        assert code == 2 and "reference: the feedforward cannot start on it" in err
        _one_line(err)


def test_memory_limit_can_be_raised(capsys):
    sets = ["--set", "rate=1e5", "--set", "duration=3600"]  # 3.6e8 samples, ~343 GiB
    code, _, err = _cli(["validate", "fb_P1_2kHz", "--quiet", *sets], capsys)
    assert code == 2 and "limit of 4 GiB" in err
    code, _, err = _cli(["validate", "fb_P1_2kHz", "--quiet", "--max-memory", "inf", *sets], capsys)
    assert code == 0, err
    code, _, err = _cli(["validate", "fb_P1_2kHz", "--max-memory", "-1"], capsys)
    assert code == 2 and "--max-memory" in err


def test_utf8_bom_is_accepted(tmp_path, capsys):
    f = tmp_path / "bom.toml"
    f.write_bytes(
        b'\xef\xbb\xbfrate = 1000.0\nduration = 0.5\n[controller.feedback]\ntype = "funnel"\n'
    )
    code, _, err = _cli(["validate", f, "--quiet"], capsys)
    assert code == 0, err


# --------------------------------------------------------------- exit codes and events


def test_run_exit_code_follows_the_status_table(tmp_path, capsys):
    tight = [
        "--set",
        "rate=250.0",
        "--set",
        "duration=15.0",
        "--set",
        "controller.feedback.funnel.c=0.03",
    ]
    code, out, _ = _cli(
        ["run", "fb_P6_1kHz", "--out", tmp_path / "a", "--no-figure", *tight], capsys
    )
    assert code == 1 and "status left_funnel" in out and "event: left_funnel" in out
    code, out, _ = _cli(
        [
            "run",
            "fb_P6_1kHz",
            "--out",
            tmp_path / "b",
            "--no-figure",
            *tight,
            "--set",
            "stop_on_exit=false",
        ],
        capsys,
    )
    assert code == 1 and "status left_funnel" in out
    info = json.loads((tmp_path / "b" / "run.json").read_text())
    kinds = {ev["kind"] for ev in info["events"]}
    assert kinds == {"left_funnel", "reentered_funnel"}
    assert info["n_samples"] == 3751  # carried on to the end
    code, shown, _ = _cli(["show", tmp_path / "b"], capsys)
    assert code == 0 and "status: left_funnel" in shown and "reentered_funnel" in shown


# ------------------------------------------------------------------- show


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("show") / "run"
    assert main(["run", "ffw_P5_1kHz", "--out", str(out), "--no-figure", *SHORT]) == 0
    return out


CORRUPT = {
    "garbage": b"garbage{",
    "truncated": None,  # the first half of the real file
    "empty": b"",
    "whitespace": b"  \n",
    "binary": b"\x89PNG\r\n\x1a\n\x00\xff",
    "list": b"[1, 2]",
    "string": b'"ok"',
    "status-int": b'{"status": 3}',
    "events-str": b'{"status": "ok", "events": "x"}',
    "events-ints": b'{"status": "ok", "events": [1, 2]}',
    "metrics-list": b'{"status": "ok", "metrics": [1]}',
    "metric-str": b'{"status": "ok", "metrics": {"u_sum_t": "x"}}',
}


@pytest.mark.parametrize("variant", sorted(CORRUPT))
def test_show_on_a_corrupt_run_json_is_one_line(variant, good_run, tmp_path, capsys):
    import shutil

    d = tmp_path / "run"
    shutil.copytree(good_run, d)
    text = (d / "run.json").read_bytes()
    content = CORRUPT[variant] if CORRUPT[variant] is not None else text[: len(text) // 2]
    (d / "run.json").write_bytes(content)
    code, out, err = _cli(["show", d], capsys)
    assert code == 2 and out == ""
    _one_line(err)
    assert "run.json" in err


def test_show_on_a_run_json_directory_or_loop(tmp_path, capsys):
    (tmp_path / "a" / "run.json").mkdir(parents=True)
    code, _, err = _cli(["show", tmp_path / "a"], capsys)
    assert code == 2 and "is a directory" in err
    (tmp_path / "b").mkdir()
    os.symlink("run.json", tmp_path / "b" / "run.json")  # a loop: unreadable
    code, _, err = _cli(["show", tmp_path / "b"], capsys)
    assert code == 2 and "cannot read" in err
    _one_line(err)
    code, _, err = _cli(["show", tmp_path / "absent"], capsys)
    assert code == 2 and "no such directory" in err


def test_show_reports_a_tampered_run_as_incomplete(good_run, tmp_path, capsys):
    import shutil

    d = tmp_path / "run"
    shutil.copytree(good_run, d)
    f = d / "timeseries.parquet"
    data = bytearray(f.read_bytes())
    data[100:164] = bytes(64)
    f.write_bytes(bytes(data))
    code, out, _ = _cli(["show", d], capsys)
    assert code == 0
    assert "incomplete: timeseries.parquet: content differs" in out


def test_show_removes_stale_temporaries(good_run, tmp_path, capsys):
    import shutil

    d = tmp_path / "run"
    shutil.copytree(good_run, d)
    p = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    stale = d / f".run.json.{int(p.stdout)}.q1w2e3.tmp"
    stale.write_text("half")
    code, out, _ = _cli(["show", d], capsys)
    assert code == 0 and "status: ok" in out and "incomplete" not in out
    assert not stale.exists()


def test_show_on_a_bench_log_has_no_metrics_and_no_keyerror(tmp_path, capsys):
    """A bench's real-time log has y, u, y_true but no error: show lists its signals."""
    from servofunnel.rt.log import ChunkLog

    cols = ["t", "seq", "y", "y_true", "u", "held"]
    log = ChunkLog(tmp_path / "twin", cols, chunk=10)
    for k in range(25):
        log.buf[log.i] = [k * 1e-3, k, 0.1 * k, 0.1 * k, 0.0, 0.0]
        log.commit()
    log.flush()  # killed before close: parts only
    code, out, err = _cli(["show", tmp_path / "twin"], capsys)
    assert code == 0, err
    assert "real-time log" in out and "samples: 25" in out
    assert "e_sum_t" not in out and "signals:" in out


def test_show_reports_a_reproductions_state(good_run, tmp_path, capsys):
    import shutil

    from servofunnel.sim.files import mark_complete

    rep = tmp_path / "paper"
    (rep / "runs").mkdir(parents=True)
    shutil.copytree(good_run, rep / "runs" / "ffw_P5_1kHz")
    (rep / "runs" / "broken").mkdir()
    (rep / "metrics.csv").write_text("run\n")
    code, out, _ = _cli(["show", rep], capsys)
    assert code == 0 and "state: incomplete" in out
    assert "ffw_P5_1kHz" in out and "broken" in out and "runs: 2" in out
    mark_complete(rep, ["metrics.csv"])
    code, out, _ = _cli(["show", rep], capsys)
    assert "state: complete" in out
    (rep / "metrics.csv").write_text("run,changed\n")
    code, out, _ = _cli(["show", rep], capsys)
    assert "state: incomplete (metrics.csv" in out


# --------------------------------------------------------------- kill -9 of run


def _run_proc(out: Path, duration: float) -> subprocess.Popen:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "servofunnel.cli",
            "run",
            "combined_P6_1kHz",
            "--out",
            str(out),
            "--set",
            f"duration={duration}",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def test_kill_9_of_run_at_seeded_moments_leaves_complete_or_nothing(tmp_path):
    """Each run into the same directory is killed at a seeded random moment; afterwards
    the directory is absent or the previous complete run, or the new complete run, and
    hash-verified; no staging directory survives the next run; show never tracebacks."""
    out = tmp_path / "run"
    t0 = time.perf_counter()
    p = _run_proc(out, 2.0)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    total = time.perf_counter() - t0
    assert check_complete(out) is None
    previous = (out / "run.json").read_bytes()
    rng = np.random.default_rng(20261214)
    for moment in rng.uniform(0.0, 1.1 * total, size=6):
        p = _run_proc(out, 1.5)
        time.sleep(moment)
        p.send_signal(signal.SIGKILL)
        _, err = p.communicate(timeout=60)
        assert b"Traceback" not in err
        assert p.returncode in (-signal.SIGKILL, 0), (p.returncode, err)
        assert out.is_dir() and check_complete(out) is None, moment
        now = (out / "run.json").read_bytes()
        n = json.loads(now)["n_samples"]
        assert n in (2001, 1501)
        assert now == previous or n == 1501
        previous = now
        shown = subprocess.run(
            [sys.executable, "-m", "servofunnel.cli", "show", str(out)],
            capture_output=True,
            text=True,
        )
        assert shown.returncode == 0 and "Traceback" not in shown.stderr
        assert "incomplete" not in shown.stdout
    p = _run_proc(out, 0.5)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert [q for q in os.listdir(tmp_path) if q.startswith(".")] == []


def test_ctrl_c_while_the_package_loads_is_one_line():
    """SIGINT at seeded moments of `servofunnel validate`, mostly inside the import."""
    exe = Path(sys.executable).parent / "servofunnel"
    if not exe.exists():
        pytest.skip("the console script is not installed next to this interpreter")
    rng = np.random.default_rng(7)
    seen = set()
    for moment in rng.uniform(0.15, 1.2, size=8):
        p = subprocess.Popen(
            [str(exe), "validate", "combined_P6_1kHz", "--quiet"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        time.sleep(moment)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
        assert "Traceback" not in err, (moment, err)
        if p.returncode == -signal.SIGINT:
            # the default action: the signal came before the interpreter had installed its
            # SIGINT handler (a loaded machine can delay start-up past the earliest moment)
            # or after finalisation removed it (the work was done: its one line is there)
            assert err in ("", "combined_P6_1kHz: valid\n"), (moment, err)
            continue
        assert p.returncode in (0, 130), (moment, p.returncode, err)
        if p.returncode == 130:
            assert err == "servofunnel: interrupted\n"
        seen.add(p.returncode)
    assert 130 in seen  # at least one interrupt landed while it was working


def test_warnings_are_one_line(tmp_path):
    """A warning (here: an empty metric window of an rt log) is one line, no source."""
    from servofunnel.rt.log import ChunkLog

    log = ChunkLog(
        tmp_path / "rt",
        ["t", "y", "u", "e", "psi"],
        chunk=10,
        meta={"transient": [0.0, 1.0], "stationary": [5.0, 6.0]},
    )
    for k in range(30):
        log.buf[log.i] = [k * 1e-3, 0.0, 0.0, 0.0, 1.0]
        log.commit()
    log.flush()
    p = subprocess.run(
        [sys.executable, "-m", "servofunnel.cli", "show", str(tmp_path / "rt")],
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0, p.stderr
    lines = p.stderr.splitlines()
    assert lines and all(ln.startswith("servofunnel: warning: ") for ln in lines), p.stderr
    assert any("stationary window [5, 6]" in ln for ln in lines)


def test_disk_full_while_writing_is_one_line_and_keeps_the_previous_run(
    tmp_path, capsys, monkeypatch
):
    import errno

    from servofunnel.sim.results import Result

    out = tmp_path / "run"
    assert _cli(["run", "ffw_P5_1kHz", "--out", out, "--no-figure", *SHORT], capsys)[0] == 0
    before = (out / "run.json").read_bytes()

    def full(self, directory, **kw):
        Path(directory).mkdir(parents=True, exist_ok=True)
        (Path(directory) / "timeseries.parquet").write_bytes(b"half")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Result, "save", full)
    code, _, err = _cli(["run", "ffw_P5_1kHz", "--out", out, "--no-figure", *SHORT], capsys)
    assert code == 2 and "No space left on device" in err and "unchanged" in err
    _one_line(err)
    assert (out / "run.json").read_bytes() == before and check_complete(out) is None
    assert [p for p in os.listdir(tmp_path) if p.startswith(".")] == []


def test_out_through_a_symlink_writes_where_it_points(tmp_path, capsys):
    real = tmp_path / "real"
    real.mkdir()
    os.symlink(real, tmp_path / "link")
    for _ in range(2):  # the second run replaces the first through the link
        code, _, err = _cli(
            ["run", "ffw_P5_1kHz", "--out", tmp_path / "link", "--no-figure", *SHORT], capsys
        )
        assert code == 0, err
    assert (tmp_path / "link").is_symlink() and check_complete(real) is None


def test_an_import_error_caused_by_ctrl_c_is_an_interrupt(monkeypatch, capsys):
    """numpy turns a KeyboardInterrupt inside its import into an ImportError (seen under
    load: 'PyCapsule_Import could not import module "datetime"'): once a Ctrl-C was
    recorded, the launcher reports an interrupt (one line, 130); without one, the error is
    not hidden."""
    import servofunnel_launcher as launcher

    def failing_import(name, *args, **kw):
        if name == "servofunnel.cli.main":
            try:
                launcher._on_sigint(signal.SIGINT, None)
            except KeyboardInterrupt:
                raise ImportError('PyCapsule_Import could not import module "datetime"') from None
        return real_import(name, *args, **kw)

    import builtins

    real_import = builtins.__import__
    monkeypatch.setattr(launcher, "_interrupted", False)
    monkeypatch.setattr(builtins, "__import__", failing_import)
    assert launcher.main() == 130
    assert capsys.readouterr().err == "servofunnel: interrupted\n"
    monkeypatch.setattr(launcher, "_interrupted", False)

    def plain_failure(name, *args, **kw):
        if name == "servofunnel.cli.main":
            raise ImportError("a real import error")
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", plain_failure)
    with pytest.raises(ImportError, match="a real import error"):
        launcher.main()
