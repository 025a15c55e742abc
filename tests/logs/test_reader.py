"""Reading back killed, truncated and corrupt recordings; files that are not recordings."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from mcap.reader import make_reader
from mcap_protobuf.writer import Writer as ProtobufWriter

from orthonav.logs.reader import TruncatedLogWarning, read_flight
from orthonav.logs.recorder import Recorder
from orthonav.nav.errors import LogError

REPO = Path(__file__).resolve().parents[2]

# One deterministic message per index, shared by the writer subprocess and the test.
GENERATOR = """
import numpy as np
from orthonav.nav import messages as m
def message(k):
    t = k / 200.0
    f = np.array([np.sin(k * 0.37), np.cos(k * 0.11), -9.81 + 1e-3 * np.sin(k)])
    if k % 10 == 9:
        return m.BaroSample(t, 100.0 + np.sin(k * 0.01) / 3.0, 0.5)
    return m.ImuSample(t, f, f[::-1] * 1e-2, 0.005)
"""
READY_AFTER = 3000
CHUNK = 4096
WRITER = GENERATOR + f"""
import sys
from orthonav.logs.recorder import Recorder
from orthonav.nav.geo import LocalFrame
rec = Recorder(sys.argv[1], LocalFrame(44.0, -123.0, 100.0), {{"test": "kill"}}, chunk_size={CHUNK}, flush_every_s=None)
k = 0
while True:                      # runs until killed
    rec.write(message(k))
    k += 1
    if k == {READY_AFTER}:
        print("ready", flush=True)
"""


def _generated(n: int) -> list:
    ns: dict = {}
    exec(GENERATOR, ns)
    return [ns["message"](k) for k in range(n)]


def _assert_prefix(got: list, full: list, same_message) -> None:
    assert len(got) <= len(full)
    for a, b in zip(full, got):
        same_message(a, b)


def test_sigkilled_writer_leaves_a_readable_prefix(tmp_path, same_message):
    path = tmp_path / "killed.mcap"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "ready", proc.stderr.read()
        proc.send_signal(signal.SIGKILL)  # mid-run: it keeps writing until the signal lands
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL

    with pytest.raises(LogError) as strict:
        read_flight(path)
    assert str(path) in str(strict.value)

    with pytest.warns(TruncatedLogWarning):
        flight = read_flight(path, recover=True)
    assert flight.truncated and flight.run == {"test": "kill"}
    survived = flight.timeline
    _assert_prefix(survived, _generated(len(survived)), same_message)
    # Everything written before "ready" is on disk except the open chunk: a chunk holds at
    # most CHUNK bytes of records, and each record here is > 100 bytes.
    assert len(survived) >= READY_AFTER - CHUNK // 100, len(survived)
    print(f"kill test: {len(survived)} messages survived ({READY_AFTER} written before the kill signal)")


def _full_recording(path: Path, frame, msgs) -> None:
    with Recorder(path, frame, {"seed": 1}, chunk_size=8 * 1024, flush_every_s=None) as rec:
        for msg in msgs:
            rec.write(msg)


@pytest.mark.parametrize("fraction", [0.2, 0.5, 0.8, 0.999])
def test_truncated_file_gives_error_or_prefix(tmp_path, frame, make_run, same_message, fraction):
    msgs = make_run(seconds=1.0)
    full = tmp_path / "full.mcap"
    _full_recording(full, frame, msgs)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(LogError, match=r"truncated or corrupt at byte \d+ of \d+.*recover=True") as strict:
        read_flight(cut)
    assert str(cut) in str(strict.value)
    assert strict.value.partial.truncated
    _assert_prefix(strict.value.partial.timeline, msgs, same_message)
    with pytest.warns(TruncatedLogWarning, match="returning the"):
        flight = read_flight(cut, recover=True)
    assert flight.truncated and flight.problem.startswith("truncated or corrupt")
    _assert_prefix(flight.timeline, msgs, same_message)
    if fraction > 0.5:
        assert len(flight.timeline) > len(msgs) // 3
    assert len(flight.timeline) < len(msgs) or fraction > 0.99


def test_corrupt_chunk_stops_at_the_last_good_one(tmp_path, frame, make_run, same_message):
    msgs = make_run(seconds=1.0)
    path = tmp_path / "bad.mcap"
    _full_recording(path, frame, msgs)
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 4
    victim = chunks[2]
    data = bytearray(path.read_bytes())
    at = victim.chunk_start_offset + victim.chunk_length - 100  # inside its compressed payload
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(LogError, match="truncated or corrupt"):
        read_flight(path)
    with pytest.warns(TruncatedLogWarning):
        flight = read_flight(path, recover=True)
    _assert_prefix(flight.timeline, msgs, same_message)
    assert 0 < len(flight.timeline) < len(msgs)


def test_files_that_are_not_recordings(tmp_path, frame):
    with pytest.raises(LogError, match="no such recording") as err:
        read_flight(tmp_path / "missing.mcap")
    assert "missing.mcap" in str(err.value)
    with pytest.raises(LogError, match="no such recording"):
        read_flight(tmp_path)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogError, match="empty.mcap: empty file"):
        read_flight(empty, recover=True)
    noise = tmp_path / "noise.mcap"
    noise.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(LogError, match="noise.mcap: not an MCAP file"):
        read_flight(noise, recover=True)
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as f:
        w = ProtobufWriter(f)
        w.write_message("/gnss", LocationFix(latitude=1.0, longitude=2.0), log_time=1, publish_time=1)
        w.finish()
    with pytest.raises(LogError, match="foreign.mcap: not an orthonav recording"):
        read_flight(foreign)
    head_only = tmp_path / "head.mcap"
    _full_recording(tmp_path / "ok.mcap", frame, [])
    head_only.write_bytes((tmp_path / "ok.mcap").read_bytes()[:30])  # magic + part of the header
    with pytest.raises(LogError, match="head.mcap"):
        read_flight(head_only, recover=True)
