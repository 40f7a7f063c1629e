"""Every reader of a run shares one set of checked loaders (issue 28, point 5): a broken file that `eval` refuses
clearly, `view` and `export` refuse the same way — never a traceback. Also: `compare` refuses a foreign
metrics.json, `verify` refuses impossible sizes, a manifest is checked in full with exact types before the
first run starts.

Twin of every row: the untouched run is read by the same command.
"""

from __future__ import annotations

import contextlib
import json
import time
import shutil
from pathlib import Path

import pytest
import torch

from maskattn.cli.main import main
from maskattn.errors import MaskAttnError


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    d = tmp_path_factory.mktemp("readers")
    assert main(["synth", "--out", str(d / "s"), "--num-frames", "12", "--size", "16", "24"]) == 0
    assert main(["reconstruct", "--model", "simulated", "--frames", str(d / "s" / "frames"), "--variant", "none", "--chunk", "8", "--overlap",
                 "4", "--out", str(d / "run")]) == 0
    assert main(["eval", str(d / "run")]) == 0
    return d


def _truncate(p: Path):
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])


BREAKS = {
    "trajectory.safetensors truncated": (lambda r: _truncate(r / "trajectory.safetensors"), "trajectory.safetensors"),
    "fused.ply truncated": (lambda r: _truncate(r / "fused.ply"), "fused.ply"),
    "summary.json a list": (lambda r: (r / "summary.json").write_text("[1, 2, 3]"), "as a JSON object"),
    "summary.json truncated": (lambda r: _truncate(r / "summary.json"), "complete JSON"),
}
READERS = {
    "eval": lambda r, t: ["eval", str(r)],
    "view": lambda r, t: ["view", str(r), "--rrd", str(t / "v.rrd")],
    "export --glb": lambda r, t: ["export", str(r), "--glb", str(t / "x.glb")],
    "export --colmap": lambda r, t: ["export", str(r), "--colmap", str(t / "colmap")],
}


@pytest.mark.parametrize("reader", list(READERS))
@pytest.mark.parametrize("broken", list(BREAKS))
def test_every_reader_refuses_a_broken_run_file_clearly(made, tmp_path, capsys, reader, broken):
    if reader == "view":
        pytest.importorskip("rerun")
    if reader == "export --glb":
        pytest.importorskip("trimesh")
    run = Path(shutil.copytree(made / "run", tmp_path / "run"))
    argv = READERS[reader](run, tmp_path)
    breaking, fragment = BREAKS[broken]
    breaking(run)
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert fragment in err and "Fix: rerun `maskattn reconstruct`" in err and "Traceback" not in err, err


@pytest.mark.parametrize("reader", list(READERS))
def test_twin_every_reader_reads_the_untouched_run(made, tmp_path, reader):
    if reader == "view":
        pytest.importorskip("rerun")
    if reader == "export --glb":
        pytest.importorskip("trimesh")
    run = Path(shutil.copytree(made / "run", tmp_path / "run"))
    assert main(READERS[reader](run, tmp_path)) == 0


@pytest.mark.parametrize("metrics, fragment", [
    ({"accuracy": 0.9}, "without (a valid) table2, table3"),
    ({"table2": {"static_from": "footprint"}, "table3": {"footprint": [1, 2]}}, "table3.footprint"),
    ([1, 2], "as a JSON object"),
])
def test_compare_refuses_a_foreign_metrics_json(made, tmp_path, capsys, metrics, fragment):
    run = Path(shutil.copytree(made / "run", tmp_path / "run"))
    (run / "metrics.json").write_text(json.dumps(metrics))
    assert main(["compare", str(run)]) == 2
    err = capsys.readouterr().err
    assert fragment in err and "maskattn eval" in err and "Traceback" not in err, err
    assert main(["compare", str(made / "run")]) == 0  # twin


@pytest.mark.parametrize("argv, fragment", [
    (["--num-frames", "-1"], "--num-frames >= 1"), (["--num-frames", "0"], "--num-frames >= 1"),
    (["--frames", "0"], "--num-frames >= 1"),  # the deprecated spelling is checked the same way
    (["--seeds", "0"], "--seeds >= 1"),
    (["--size", "0", "0"], "both positive"), (["--size", "-14", "14"], "both positive"),
])
def test_verify_refuses_impossible_sizes(capsys, argv, fragment):
    assert main(["verify", "--model", "standin", *argv]) == 2
    assert fragment in capsys.readouterr().err


def test_twin_verify_runs_on_sane_sizes():
    assert main(["verify", "--model", "standin", "--frames", "2", "--size", "28", "28", "--seeds", "1"]) == 0


def test_verify_refuses_a_meta_device_model():
    from maskattn import verify
    from maskattn.testing import TinyReconstructor

    model = TinyReconstructor(seed=0)
    images, masks = torch.rand(1, 2, 3, 28, 28), torch.zeros(1, 2, 28, 28, dtype=torch.bool)
    masks[0, 0, :14, :14] = True
    with pytest.raises(MaskAttnError, match="meta device"):
        verify(model.to("meta"), images, masks, seeds=1)
    verify(TinyReconstructor(seed=0), images, masks, seeds=1)  # twin


# ------------------------------------------------------------------ manifests: everything checked up front
@pytest.mark.parametrize("bad, fragment", [
    ({"chunk": 8.9}, "chunk as an integer"), ({"overlap": 4.7}, "overlap as an integer"),
    ({"stride": True}, "stride as an integer"), ({"chunk": "8"}, "chunk as an integer"),
    ({"noise": False}, "noise as a number"), ({"chunk": 2}, "chunk > overlap"), ({"masks": 3}, "masks as a string"),
])
def test_manifest_runs_are_checked_in_full_before_the_first_starts(made, tmp_path, capsys, bad, fragment):
    good = {"frames": str(made / "s" / "frames"), "out": str(tmp_path / "a")}
    runs = [good, {"frames": str(made / "s" / "frames"), "out": str(tmp_path / "b"), **bad}]
    (tmp_path / "m.json").write_text(json.dumps({"runs": runs}))
    argv = ["reconstruct", "--model", "simulated", "--manifest", str(tmp_path / "m.json"), "--variant", "none", "--chunk", "8", "--overlap", "4"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "run 1" in err and fragment in err, err
    assert not (tmp_path / "a").exists()  # run 0 never started
    (tmp_path / "m.json").write_text(json.dumps({"runs": [good]}))
    assert main(argv) == 0  # twin


def test_twin_manifest_numbers_of_the_right_type_are_taken(made, tmp_path):
    runs = [{"frames": str(made / "s" / "frames"), "out": str(tmp_path / "a"), "chunk": 6, "overlap": 3,
             "noise": 0, "no_resume": True}]
    (tmp_path / "m.json").write_text(json.dumps({"runs": runs}))
    assert main(["reconstruct", "--model", "simulated", "--manifest", str(tmp_path / "m.json"), "--variant", "none"]) == 0
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["chunk"] == 6


def test_a_ray_address_that_does_not_answer_is_refused_naming_it(monkeypatch):
    """A closed local port: refused at once, naming the address (it hung past 300 s). Twin: a listening port
    passes the check (what Ray then makes of it is Ray's)."""
    import socket

    from maskattn.recon import executors

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed once the block ends
    with pytest.raises(MaskAttnError, match=f"127.0.0.1:{port}"):
        executors._check_answers(f"ray://127.0.0.1:{port}", timeout=5)
    with _listener(b"\x00\x00\x00\x04\x00\x00\x00\x00\x00") as port:  # an HTTP/2 server's first frame: SETTINGS
        executors._check_answers(f"127.0.0.1:{port}", timeout=5)
    executors._check_answers("auto")  # not HOST:PORT: left to Ray


@contextlib.contextmanager
def _listener(answer: bytes | None):
    """A server on 127.0.0.1 that accepts and then answers ``answer`` (None: says nothing) until the block ends."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen()
    srv.settimeout(0.2)
    stop, held = threading.Event(), []

    def serve():
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except OSError:
                continue
            held.append(conn)
            if answer is not None:
                conn.sendall(answer)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield srv.getsockname()[1]
    finally:
        stop.set()
        t.join(5)
        for c in held:
            c.close()
        srv.close()


@pytest.mark.parametrize("answer", [None, b"HTTP/1.1 200 OK\r\n\r\n", b"\xff" * 64])
def test_a_loopback_listener_that_is_silent_or_answers_junk_is_refused(answer):
    from maskattn.recon import executors

    with _listener(answer) as port:
        t0 = time.monotonic()
        with pytest.raises(MaskAttnError, match=f"127.0.0.1:{port}"):
            executors._check_answers(f"127.0.0.1:{port}", timeout=2)
        assert time.monotonic() - t0 < 4


@pytest.mark.parametrize("address", ["127.0.0.1:99999", "ray://127.0.0.1:0", "127.0.0.1:http", "ftp://127.0.0.1:1"])
def test_a_ray_address_that_cannot_be_one_is_refused_at_once(address, capsys, tmp_path):
    pytest.importorskip("ray")
    t0 = time.monotonic()
    assert main(["reconstruct", "--model", "simulated", "--frames", str(tmp_path), "--out", str(tmp_path / "o"),
                 "--executor", "ray", "--address", address]) == 2
    assert time.monotonic() - t0 < 10
    err = capsys.readouterr().err
    assert "--address" in err and "Traceback" not in err, err


def test_the_cli_refuses_a_silent_listener_within_10_s(capsys, tmp_path):
    pytest.importorskip("ray")
    with _listener(None) as port:
        t0 = time.monotonic()
        assert main(["reconstruct", "--model", "simulated", "--frames", str(tmp_path), "--out", str(tmp_path / "o"),
                     "--executor", "ray", "--address", f"127.0.0.1:{port}"]) == 2
        assert time.monotonic() - t0 < 12  # ANSWER_TIMEOUT is 10 s
    assert f"127.0.0.1:{port}" in capsys.readouterr().err
