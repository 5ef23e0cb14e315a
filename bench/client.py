"""The benchmarks' HTTP side: start and stop `cabbie serve`, and a small keep-alive HTTP/1.1
client on asyncio (raw requests on open connections, so the client costs little of the
machine's cores), used by bench/serve.py and bench/live.py alike.
"""

from __future__ import annotations

import asyncio
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np


def stats(lat_s: list[float]) -> tuple[float, float]:
    """Return (p50, p99) in milliseconds."""
    a = np.array(lat_s) * 1000
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


async def post(
    reader: asyncio.StreamReader,
    writer: asyncio.StreamWriter,
    path: bytes,
    body: bytes,
    content_type: bytes = b"application/json",
) -> int:
    """Send one POST on an open connection; return the status once the body has arrived."""
    writer.write(
        b"POST " + path + b" HTTP/1.1\r\nHost: bench\r\nContent-Type: " + content_type + b"\r\n"
        b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n" + body
    )
    await writer.drain()
    head = await reader.readuntil(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1])
    length = 0
    for line in head.split(b"\r\n")[1:]:
        if line.lower().startswith(b"content-length:"):
            length = int(line.split(b":", 1)[1])
    await reader.readexactly(length)
    return status


async def load(
    port: int, path: bytes, bodies: list[bytes], concurrency: int
) -> tuple[list[float], int, float]:
    """Send every body over ``concurrency`` connections; return (latencies, errors, wall)."""
    latencies: list[float] = []
    errors = 0
    queue = iter(range(len(bodies)))

    async def worker() -> None:
        nonlocal errors
        reader, writer = await asyncio.open_connection("127.0.0.1", port, limit=2**24)
        try:
            for i in queue:
                t = time.perf_counter()
                try:
                    status = await post(reader, writer, path, bodies[i])
                except (OSError, asyncio.IncompleteReadError, ValueError):
                    errors += 1
                    writer.close()
                    reader, writer = await asyncio.open_connection("127.0.0.1", port, limit=2**24)
                    continue
                latencies.append(time.perf_counter() - t)
                errors += status != 200
        finally:
            writer.close()

    t0 = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(concurrency)))
    return latencies, errors, time.perf_counter() - t0


async def get(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, path: bytes) -> int:
    """Send one GET on an open connection; return the status once the body has arrived."""
    writer.write(b"GET " + path + b" HTTP/1.1\r\nHost: bench\r\n\r\n")
    await writer.drain()
    head = await reader.readuntil(b"\r\n\r\n")
    length = next(
        (
            int(x.split(b":", 1)[1])
            for x in head.split(b"\r\n")
            if x.lower().startswith(b"content-length:")
        ),
        0,
    )
    await reader.readexactly(length)
    return int(head.split(b" ", 2)[1])


def free_port() -> int:
    """Return a free loopback port (closed again: the server binds it next)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(run: Path, port: int, log: Path, *more: str) -> subprocess.Popen[bytes]:
    """Start `cabbie serve` on ``port`` (``more``: its other options); return the process
    once /health answers."""
    cmd = [sys.executable, "-c", "from cabbie.entry import main; main()", "serve"]
    cmd += ["--run", str(run), "--port", str(port), "--threads", "1", *more]
    with log.open("wb") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"cabbie serve exited {proc.returncode}:\n{log.read_text()}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=2) as r:
                if r.status == 200:
                    return proc
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit("cabbie serve did not answer /health within 600 s")


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    """Stop the server (SIGINT: uvicorn's clean shutdown; killed after 10 s)."""
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
