"""Probe tools for the relay tests and benchmark: free ports, relay subprocess, paced clients.

Probe payload: ``<qq`` (sequence number, send time ``time.monotonic_ns()``) plus padding;
one host shares the monotonic clock across processes, so receive minus send time is the
realized one-way delay.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import zenoh

from plumbing.zenoh_io import wait_for_relay

PROBE = struct.Struct("<qq")  # seq, send time monotonic_ns


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RelayProcess:
    """A ``teleop-netem`` subprocess in its own session, stderr drained by a thread."""

    def __init__(self, args: list[str], exe: list[str] | None = None) -> None:
        cmd = (exe or [sys.executable, "-m", "netem.relay"]) + args
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        self.stderr_lines: list[str] = []
        self.stdout = ""
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.stderr_lines.append(line.rstrip("\n"))
            if "listening on" in line:
                self._ready.set()
        self._ready.set()

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        """Wait for the relay's "listening on" line [s]; kill it and raise on failure."""
        if not self._ready.wait(timeout_s) or self.proc.poll() is not None:
            self.kill()
            raise RuntimeError(f"relay did not start: {self.stderr_lines}")

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 15.0) -> int:
        """Signal the process group, wait, keep stdout; return the exit status."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise
        self.stdout = out or ""
        self._thread.join(timeout=2)
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL the process group if still running."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)


@contextlib.contextmanager
def relay(args: list[str], exe: list[str] | None = None) -> Iterator[RelayProcess]:
    """Run a relay for the duration of a ``with`` block; always stopped, killed if needed."""
    r = RelayProcess(args, exe)
    try:
        r.wait_ready()
        yield r
    finally:
        if r.proc.poll() is None:
            try:
                r.stop()
            finally:
                r.kill()


def client_session(endpoint: str) -> zenoh.Session:
    """Zenoh client session connected to ``endpoint``, multicast scouting off."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def probe_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    """A probe's publisher: express, and BLOCK, as the stations' are.

    Zenoh's default (DROP) gives up on a put after 1 ms while the session's TX thread is
    starved: on a loaded 2-core host 2-9 of 3000 probes never reached the relay, which is
    the probe's own loss, not the relay's.
    """
    return session.declare_publisher(
        key, express=True, congestion_control=zenoh.CongestionControl.BLOCK
    )


def wait_matched(*pubs: zenoh.Publisher, timeout_s: float = 10.0) -> bool:
    """Wait until every publisher has a matching subscriber (the relay's ``.../sent``).

    A relay accepts clients before its subscribers are known to them; a put before that has
    no route and is dropped. A receiver declared on the same session before the publishers
    is known to the relay by then (one link, declarations in order).
    """
    never = threading.Event()  # a test's wait ends by its timeout, not by a signal
    return all(wait_for_relay(p, never, lambda: None, timeout_s) for p in pubs)


class Receiver:
    """Collects (seq, send_ns, recv_ns) of probe messages on one key."""

    def __init__(self, session: zenoh.Session, key: str, sleep_s: float = 0.0) -> None:
        self.got: list[tuple[int, int, int]] = []
        self._sleep_s = sleep_s
        self.sub = session.declare_subscriber(key, self._cb)

    def _cb(self, sample: zenoh.Sample) -> None:
        t = time.monotonic_ns()
        seq, t0 = PROBE.unpack_from(sample.payload.to_bytes())
        self.got.append((seq, t0, t))
        if self._sleep_s:
            time.sleep(self._sleep_s)

    def delays_s(self) -> list[float]:
        """Realized one-way delays [s] in arrival order."""
        return [(t - t0) * 1e-9 for _, t0, t in self.got]


def paced_publish(
    pubs: list[zenoh.Publisher],
    n: int,
    rate_hz: float,
    pad: int = 84,
    on_step: object = None,
) -> list[int]:
    """Publish n probes at rate_hz on every publisher; returns send times [ns]."""
    period = round(1e9 / rate_hz)
    t_next = time.monotonic_ns()
    sent = []
    filler = b"x" * pad
    for k in range(n):
        now = time.monotonic_ns()
        if t_next > now:
            time.sleep((t_next - now) * 1e-9)
        t = time.monotonic_ns()
        data = PROBE.pack(k, t) + filler
        for p in pubs:
            p.put(data)
        sent.append(t)
        if callable(on_step):
            on_step(k)
        t_next += period
    return sent
