"""A full disk while recording: the run ends with status `recording_failed` (exit 3, one clear
line naming flight.mcap), its report and metrics are written for what was flown, and the MCAP
written before the refusal still reads (as a truncated recording, which `replay` scores).

The full disk is a file-size limit (RLIMIT_FSIZE, with SIGXFSZ ignored so the write fails with
EFBIG as it would with ENOSPC) on a real child process."""

from __future__ import annotations

import json
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from orthonav.logs.reader import read_flight

ORTHONAV = str(Path(sys.executable).with_name("orthonav"))
LIMIT_BYTES = 1_500_000  # the demo's recording passes this within its first ~10 s (PNG frames)


def _file_size_limit() -> None:
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT_BYTES, LIMIT_BYTES))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RLIMIT_FSIZE is how this test fills the disk")
def test_a_full_disk_ends_the_run_cleanly_and_keeps_the_recording(tmp_path):
    out = tmp_path / "run"
    done = subprocess.run([ORTHONAV, "run", "demo", "--out", str(out), "--set", "duration_s=40", "--set", "record.rerun=false"],
                          preexec_fn=_file_size_limit, capture_output=True, text=True, timeout=300)
    assert done.returncode == 3, done.stdout + done.stderr
    assert "Traceback" not in done.stdout + done.stderr
    assert "recording_failed" in done.stdout and "flight.mcap: cannot write the recording" in done.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "recording_failed" and 0 < metrics["duration_s"] < 40
    assert (out / "report.md").is_file() and (out / "error.png").is_file()
    with pytest.warns(UserWarning, match="truncated|returning"):
        flight = read_flight(out / "flight.mcap", recover=True)
    assert flight.truncated and len(flight.imu) > 100 and flight.truth  # what was recorded before is kept
    replayed = subprocess.run([ORTHONAV, "replay", str(out / "flight.mcap"), "--out", str(tmp_path / "replay")],
                              capture_output=True, text=True, timeout=300)
    assert replayed.returncode == 3 and "truncated" in replayed.stdout + replayed.stderr, replayed.stdout + replayed.stderr
