"""A real OS pipe between two processes: each message arrives before the next one is written."""

from __future__ import annotations

import subprocess
import sys
import threading

from soundservo.log.reader import LogReader

# The writer process writes message i, then waits for the reader to acknowledge it on stdin before
# writing message i + 1. If the writer buffered, the reader would never see message i and the
# test would time out instead of passing.
WRITER = r"""
import sys
from soundservo.log.records import CmdVel, Message
from soundservo.log.writer import LogWriter
with LogWriter("-") as w:
    for i in range(5):
        w.write(Message("/cmd_vel", i, CmdVel(float(i), 0.0)))
        assert sys.stdin.readline().strip() == str(i)
"""


def test_reader_gets_message_n_before_writer_writes_n_plus_1():
    proc = subprocess.Popen([sys.executable, "-c", WRITER], stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    got: list[float] = []

    def read() -> None:
        for msg in LogReader(proc.stdout):
            got.append(msg.record.u)
            proc.stdin.write(f"{int(msg.record.u)}\n".encode())
            proc.stdin.flush()

    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(timeout=30)
    alive = t.is_alive()
    if alive:
        proc.kill()
    assert not alive, f"reader stalled after {got}: the writer does not flush per message"
    assert got == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert proc.wait(timeout=30) == 0


def test_soundservo_info_reads_a_stream_from_a_pipe(tmp_path):
    code = (
        "from soundservo.log.records import *\nfrom soundservo.log.writer import LogWriter\n"
        "with LogWriter('-') as w:\n    [w.write(Message('/cmd_vel', i, CmdVel(1.0, 0.0))) for i in range(3)]\n"
    )
    producer = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE)
    out = subprocess.run(
        [sys.executable, "-m", "soundservo", "info", "-"],
        stdin=producer.stdout,
        capture_output=True,
        text=True,
        timeout=60,
    )
    producer.wait()
    assert out.returncode == 0, out.stderr
    assert "/cmd_vel" in out.stdout and "geometry_msgs/msg/Twist" in out.stdout
