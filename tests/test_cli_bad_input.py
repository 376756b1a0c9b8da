"""Bad arguments and files on the command line (docs/safety.md, "Sessions and the command
line"): one line naming the argument or the file and its field, exit 2, before anything
moves or is written; an existing output is never overwritten."""

from __future__ import annotations

import pytest

from usacq.cli import main


@pytest.fixture
def files(tmp_path):
    (tmp_path / "bad.h5").write_text("not a log")
    (tmp_path / "bad.igs.mha").write_text("garbage")
    (tmp_path / "port.toml").write_text('[robot]\nbackend = "igtl"\nport = "x"\n')
    (tmp_path / "section.toml").write_text("[robt]\n")
    (tmp_path / "exists.toml").write_text("")
    (tmp_path / "binary.toml").write_bytes(b"\x89HDF\r\n\x1a\n")
    (tmp_path / "outdir.toml").write_text(
        f'[session]\noutput_dir = "{tmp_path}/exists.toml/rec"\n[sim]\nscene = "phantom_0"\n'
        '[plugins]\nenabled = ["normal_align"]\n'
    )
    return tmp_path


CASES = [
    (["align-offline", "{d}/missing.h5"], "{d}/missing.h5: no such file"),
    (["align-offline", "{d}/bad.h5"], "{d}/bad.h5: not a readable HDF5 file"),
    (["identify-mounting", "{d}/bad.h5"], "{d}/bad.h5"),
    (["align", "--sim", "nosuch"], "unknown scene 'nosuch'"),
    (["align", "--sim", "forearm", "--tilt", "40"], "tilt: expected |tilt| <= 30 deg"),
    (["align", "--config", "{d}/missing.toml"], "{d}/missing.toml: cannot read"),
    (["align", "--config", "{d}/port.toml"], "{d}/port.toml: robot.port: expected an integer"),
    (["align", "--config", "{d}/section.toml"], "unknown section(s) ['robt']"),
    # a binary file gave the codec's message, naming no file
    (["align", "--config", "{d}/binary.toml"], "{d}/binary.toml: not a TOML text file"),
    (["sweep", "--config", "{d}/binary.toml"], "{d}/binary.toml: not a TOML text file"),
    (["sweep", "--sim", "forearm", "--speed", "-5", "--out", "{d}/new"], "--speed: expected"),
    (["sweep", "--sim", "forearm", "--length", "500", "--out", "{d}/new"], "--length: expected"),
    (["sweep", "--config", "{d}/port.toml"], "{d}/port.toml: robot.port"),
    (["sim", "serve", "--robot-port", "70000"], "--robot-port: expected 0..65535, got 70000"),
    (["sim", "serve", "--host", "0.0.0.0"],
     "--host: '0.0.0.0' is not a loopback address (the simulator serves this machine only)"),
    # two peers on one port: the error named neither
    (["sim", "serve", "--robot-port", "18990", "--image-port", "18990"],
     "--image-port and --robot-port are both 18990"),
    (["sim", "serve", "--scene", "nosuch"], "unknown scene 'nosuch'"),
    (["sim", "serve", "--write-config", "{d}/exists.toml"], "exists (--overwrite replaces it)"),
    (["datasets", "make", "nosuch"], "unknown data set 'nosuch'"),
    (["sweep", "--sim", "forearm", "--out", "{d}/exists.toml"], "--out {d}/exists.toml: exists"),
    (["sweep", "--sim", "forearm", "--out", "{d}/exists.toml/rec"], "exists.toml is not a folder"),
    # outputs written after the motion are checked before it (the log was lost after it)
    (["align", "--sim", "forearm", "--out", "{d}"], "--out {d}: is a folder"),
    (["align", "--sim", "forearm", "--out", "{d}/no/a.h5"], "the folder {d}/no does not exist"),
    (["align", "--sim", "forearm", "--out", "{d}/exists.toml"], "exists (--overwrite replaces"),
    (["align", "--config", "{d}/port.toml", "--out", "{d}"], "--out {d}: is a folder"),
    # the simulator's own checks raised from inside it (a traceback), or let NaN through
    (["align", "--sim", "forearm", "--tilt-in", "90"], "--tilt-in: expected a finite angle"),
    (["align", "--sim", "forearm", "--tilt-out", "nan"], "within +-60 deg, got nan"),
    (["align", "--sim", "forearm", "--seed", "-1"], "--seed: expected an integer >= 0, got -1"),
    (["calibrate-sensor", "--sim", "forearm", "--dwell", "nan"], "--dwell: expected 0-60 s"),
    (["sim", "serve", "--duration", "-1"], "--duration: expected > 0 s, got -1"),
    (["sim", "serve", "--duration", "nan"], "--duration: expected > 0 s, got nan"),
    (["sim", "serve", "--write-config", "{d}"], "--write-config {d}: is a folder"),
    (["sim", "serve", "--write-config", "{d}/no/lab.toml"], "the folder {d}/no does not"),
]
# Each opens the simulated session (seconds): refused before any motion, not before the world.
SLOW = [
    (["sweep", "--sim", "forearm", "--speed", "1000", "--out", "{d}/new"], "--speed: expected"),
    (["sweep", "--sim", "forearm", "--length", "-10", "--out", "{d}/new"], "--length: expected"),
    (["sweep", "--sim", "forearm", "--force", "100", "--out", "{d}/new"], "--force: expected"),
    # the configuration's output folder, where the log and the sweep go after the motion
    (["align", "--config", "{d}/outdir.toml"], "session.output_dir {d}/exists.toml/rec: {d}/"),
    (["sweep", "--config", "{d}/outdir.toml"], "exists.toml is not a folder"),
]


@pytest.mark.parametrize(
    ("argv", "expected"),
    [pytest.param(a, e, id=" ".join(a[:5])) for a, e in CASES]
    + [pytest.param(a, e, id=" ".join(a[:5]), marks=pytest.mark.slow) for a, e in SLOW],
)
def test_bad_input_is_one_line_and_exit_2(files, capsys, argv, expected):
    d = str(files)
    before = sorted(p.name for p in files.iterdir())
    code = main([a.format(d=d) for a in argv])
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("usacq ") and expected.format(d=d) in last
    assert sorted(p.name for p in files.iterdir()) == before  # nothing written
    assert (files / "exists.toml").read_text() == ""  # nothing overwritten


def test_sim_serve_names_the_port_in_use(capsys):
    """A port already taken: the error said 'cannot listen on 127.0.0.1' and not which of
    the four ports."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        code = main(["sim", "serve", "--robot-port", str(port), "--netft-port", "0",
                     "--netft-http-port", "0", "--image-port", "0", "--duration", "1"])
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert code == 2
    assert f"(--robot-port {port} in use)" in last
