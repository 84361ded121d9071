"""MAVProxy as a real ground station: `mavproxy.py` in a process of its own, fed commands on its
stdin, its console read line by line on a thread so a test can wait for what it prints."""
from __future__ import annotations

import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path


class Mavproxy:
    def __init__(self, port: int, workdir: Path, source_system: int = 250):
        script = shutil.which("mavproxy.py", path=os.path.dirname(sys.executable))
        assert script, "MAVProxy is a test dependency (pyproject [test])"
        self.process = subprocess.Popen([sys.executable, script, f"--master=udpin:127.0.0.1:{port}",
                                         f"--source-system={source_system}", f"--state-basedir={workdir}", "--nowait"],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        text=True, cwd=workdir)
        self.seen: list[str] = []
        self._lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [self._lines.put(line) for line in self.process.stdout], daemon=True).start()

    def expect(self, text: str, timeout_s: float = 60.0) -> str:
        """The first line from now on that holds `text`; AssertionError with the console's tail if none."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._lines.get(timeout=0.5)
            except queue.Empty:
                continue
            self.seen.append(line)
            if text in line:
                return line
        raise AssertionError(f"MAVProxy never printed {text!r}:\n{''.join(self.seen[-40:])}")

    def send(self, command: str) -> None:
        self.process.stdin.write(command + "\n")
        self.process.stdin.flush()

    def close(self) -> None:
        try:
            self.send("exit")
            self.process.wait(timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            self.process.kill()
            self.process.wait()
