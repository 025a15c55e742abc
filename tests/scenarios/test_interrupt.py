"""A run stopped by SIGTERM (a `timeout`, a scheduler, `kill`) or Ctrl-C keeps what it has: status
"interrupted", exit code 3, metrics.json and a readable recording up to the stop."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from orthonav.logs.reader import read_flight
from orthonav.scenarios.cli_common import EXIT_SIGTERM
from orthonav.scenarios.loader import load_scenario
from orthonav.scenarios.runner import run


def test_sigterm_ends_the_run_with_everything_written(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-c", "from orthonav.scenarios.cli import app; app()", "run", "demo", "--out", str(out), "--set", 'fix_source.kind="oracle"',
           "--set", "duration_s=600"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "COLUMNS": "120"})
    deadline = time.monotonic() + 120
    while not (out / "flight.mcap").exists() or (out / "flight.mcap").stat().st_size < 200_000:
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read().decode() if proc.poll() else "no progress"
        time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    text = proc.communicate(timeout=120)[0].decode()
    assert proc.returncode == EXIT_SIGTERM, text
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "interrupted" and "SIGTERM" in m["reason"] and 0 < m["duration_s"] < 600
    flight = read_flight(out / "flight.mcap")
    assert not flight.truncated and flight.truth[-1].t > 0


def test_ctrl_c_in_the_loop_is_a_result(tmp_path):
    s = load_scenario("demo", ['fix_source.kind="oracle"', "duration_s=60", "record.enabled=false"])

    def progress(t: float, total: float) -> None:
        if t >= 5.0:
            raise KeyboardInterrupt

    r = run(s, Path(tmp_path), progress=progress)
    assert r.status == "interrupted" and r.reason.startswith("interrupted by Ctrl-C at t=")
    assert 5.0 <= r.t_end < 7.0 and len(r.t) > 0


def test_a_second_interrupt_while_the_outputs_are_written_aborts_at_once(tmp_path):
    """A real child process: inside second_interrupt_aborts (what an interrupted run writes its
    outputs under) a Ctrl-C ends it at once with 130 and a line saying what may be missing."""
    script = ("import os, signal, time\n"
              "from orthonav.scenarios.cli_common import second_interrupt_aborts\n"
              "with second_interrupt_aborts():\n"
              "    os.kill(os.getpid(), signal.SIGINT)\n"
              "    time.sleep(30)\n"
              "print('not reached')\n")
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 130 and time.monotonic() - t0 < 20, proc.stderr
    assert "aborted by a second Ctrl-C" in proc.stderr and "not reached" not in proc.stdout
