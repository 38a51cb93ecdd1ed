"""Issue 11 classes 1 and 7: `endoar record` never destroys its input or an old recording, and a server that never
answers is an error with no empty file left behind."""

from __future__ import annotations

import json
import socket

import numpy as np

from endoar.cli.entry_points import main
from endoar.io.mcap import McapRecorder, read_tracking
from endoar.streams.records import ToolPose, TrackingSample


def _recording(path, n: int, x0: float = 0.0) -> None:
    with McapRecorder(path, tf=False) as rec:
        for i in range(n):
            pose = np.eye(4)
            pose[:3, 3] = [x0 + i, 0.0, 0.0]
            rec.write_tracking(TrackingSample(10**9 + i * 10**7, i, {"Stylus": ToolPose(pose)}))


def _run(capsys, *argv):
    code = main([*map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_record_refuses_its_own_input_and_replaces_atomically(capsys, tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    _recording(a, 30)
    before = a.read_bytes()
    code, out, err = _run(capsys, "record", a, "--source", a, "--overwrite", "--json")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1 and "output file itself" in err
    assert a.read_bytes() == before  # untouched
    (tmp_path / "link.mcap").symlink_to(a)  # the same file under another name
    code, _, err = _run(capsys, "record", tmp_path / "link.mcap", "--source", a, "--overwrite", "--json")
    assert code == 2 and a.read_bytes() == before
    _recording(b, 5, x0=100.0)
    code, _, err = _run(capsys, "record", b, "--source", a, "--json")  # no --overwrite: refused, b kept
    assert code == 2 and "already exists" in err and len(read_tracking(b)) == 5
    code, out, err = _run(capsys, "record", b, "--source", a, "--overwrite", "--json")
    assert code == 0, err
    assert json.loads(out)["n_samples"] == 30 and len(read_tracking(b)) == 30
    assert not (tmp_path / "b.partial.mcap").exists()


def test_record_from_a_server_that_never_answers(capsys, tmp_path):
    with socket.socket() as s:  # a port with nobody listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out_file = tmp_path / "none.mcap"
    code, out, err = _run(capsys, "record", out_file, "--port", port, "--duration", 0.5, "--json")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert f"127.0.0.1:{port}" in err and not out_file.exists()
