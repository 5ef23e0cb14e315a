"""``cabbie serve --live --workers N``: routes answered by N processes, fleet fixes by one.

One Python process that both applies batches of fixes and answers routes shares one GIL
between them: a route waits for the ingest's Python parts, and on a machine of few cores the
routes of one event loop queue behind each other. Here the work is split by process:

- **The supervisor** (``cabbie serve`` itself) listens on the port, starts the others, starts
  again any that exits (and says so on stderr), and stops them all on Ctrl-C or SIGTERM. The
  processes it starts end with it, even when it is killed (``PR_SET_PDEATHSIG``).
- **The ingest process** is the single-process live service (:class:`~cabbie.serve.live.
  LiveService`: the journal and snapshot under RUN/live/, batch ids applied once, the token,
  the limits) serving its whole app on a Unix socket in a folder only its user may open
  (0700). After each routes' snapshot it makes (at most once a second while batches come, at
  once when the fleet's slot moves on, and a second after the last batch of a burst) it
  publishes what routes read of the live state to RUN/live/view.npz (:mod:`cabbie.live.view`).
- **N route workers** share the listening socket (the kernel hands each new connection to one
  of them) and answer ``/route``, ``/routes``, ``/table`` and every read endpoint from the run
  and the published view: a thread re-reads the view when its file changes and makes the live
  day's snapshot from it with the same code, on the same arrays, as the ingest process
  (``Now.use``), so a worker's route equals the single process's on the same state.
  ``POST /fixes`` and ``GET /live`` are checked (token, body size and type) and forwarded to
  the ingest process as they came, its answer sent back as it is: one error shape, and a
  batch that meets a restarting ingest process gets 503 (send it again: a batch id is applied
  once).
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import multiprocessing
import shutil
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from multiprocessing.synchronize import Event
from pathlib import Path
from typing import Any

import uvicorn
from fastapi import FastAPI

from cabbie.errors import CabbieError
from cabbie.ingest.config import IngestConfig
from cabbie.live.view import VIEW_NAME
from cabbie.serve.app import create_app
from cabbie.serve.forward import IngestLink, ViewWatcher
from cabbie.serve.live import SWITCH_INTERVAL_S, LiveService
from cabbie.serve.now import Now
from cabbie.serve.service import load_service

#: Restarts of one process within ``RESTART_WINDOW_S`` before the supervisor gives up.
MAX_RESTARTS = 5
RESTART_WINDOW_S = 60.0


# --- the processes ---------------------------------------------------------------------------


def _die_with_parent() -> None:
    """Have the kernel end this process when the supervisor ends (Linux; elsewhere a no-op)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _child(main: Callable[..., None], *args: Any) -> None:
    """Run a process's main; a CabbieError is its one line on stderr and exit status 2."""
    _die_with_parent()
    try:
        main(*args)
    except CabbieError as exc:
        print(f"cabbie serve: {exc}", file=sys.stderr)
        sys.exit(2)


def _serve(app: FastAPI, sock: socket.socket) -> None:
    gc.freeze()  # the loaded run never becomes garbage (see cli.serve)
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    uvicorn.Server(uvicorn.Config(app, log_level="warning")).run(sockets=[sock])


def ingest_process(*args: Any) -> None:
    """The ingest process: the live service on the Unix socket ``address``, publishing."""
    _child(_ingest_main, *args)


def _ingest_main(
    run: str, address: str, token: str | None, snapshot_every: int, threads: int, ready: Event
) -> None:
    service = load_service(run, threads=threads)
    live = LiveService(service, token=token, snapshot_every=snapshot_every, publish=True)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    Path(address).unlink(missing_ok=True)  # left by an ingest process that was killed
    sock.bind(address)
    sock.listen(256)

    def late() -> None:
        while True:
            time.sleep(0.1)
            live.publish_late()

    threading.Thread(target=late, name="publish-late", daemon=True).start()
    ready.set()
    _serve(create_app(service, live), sock)


def route_process(*args: Any) -> None:
    """A route worker: the run's app on the shared socket, live from the published view."""
    _child(_route_main, *args)


def _route_main(
    run: str,
    sock: socket.socket,
    address: str,
    token: str | None,
    threads: int,
    ready: Event,
) -> None:
    service = load_service(run, threads=threads)
    cfg = IngestConfig.from_dict(service.run.read_manifest()["config"])
    now = Now(service)
    watcher = ViewWatcher(service.run.root / "live" / VIEW_NAME, now, cfg)
    watcher.wait_first()
    watcher.start()
    app = create_app(service, now=now, forward=IngestLink(address, token))
    ready.set()
    _serve(app, sock)


class Supervisor:
    """Starts the ingest process and the route workers, and starts again any that exits."""

    def __init__(
        self,
        run: Path,
        sock: socket.socket,
        *,
        workers: int,
        token: str | None,
        snapshot_every: int,
        threads: int,
        say: Callable[[str], None],
    ) -> None:
        self.ctx = multiprocessing.get_context("spawn")
        self.run, self.sock, self.workers = run, sock, workers
        self.token, self.snapshot_every, self.threads = token, snapshot_every, threads
        self.say = say
        # The ingest's socket, in a folder of the supervisor's only (0700), removed at stop.
        self.folder = Path(tempfile.mkdtemp(prefix="cabbie-serve-"))
        self.address = str(self.folder / "ingest.sock")
        self.procs: dict[str, Any] = {}
        self.ready: dict[str, Event] = {}
        self.exits: dict[str, list[float]] = {}
        self.stopping = threading.Event()

    def _start(self, name: str) -> None:
        ready = self.ctx.Event()
        if name == "ingest":
            target: Callable[..., None] = ingest_process
            args: tuple[Any, ...] = (
                str(self.run), self.address, self.token, self.snapshot_every, self.threads, ready
            )  # fmt: skip
        else:
            target = route_process
            args = (str(self.run), self.sock, self.address, self.token, self.threads, ready)
        proc = self.ctx.Process(target=target, args=args, name=f"cabbie-{name}", daemon=False)
        proc.start()
        self.procs[name], self.ready[name] = proc, ready

    def start(self) -> None:
        """Start every process; return once each serves (CabbieError if one exits first)."""
        (self.run / "live").mkdir(exist_ok=True)
        (self.run / "live" / VIEW_NAME).unlink(missing_ok=True)  # a worker waits for a new one
        for name in self.names():
            self._start(name)
        for name in self.names():
            while not self.ready[name].wait(0.2):
                if self.stopping.is_set():
                    return
                if not self.procs[name].is_alive():
                    self.stop()
                    code = self.procs[name].exitcode
                    raise CabbieError(
                        f"serve --workers: the {name} process exited ({code}) "
                        "before it served; see the lines above"
                    )

    def names(self) -> list[str]:
        return ["ingest", *(f"worker {i + 1}" for i in range(self.workers))]

    def watch(self) -> None:
        """Start again any process that exits, until ``stop`` (CabbieError when one keeps
        exiting: ``MAX_RESTARTS`` times within ``RESTART_WINDOW_S``)."""
        while not self.stopping.wait(0.2):
            for name, proc in list(self.procs.items()):
                if proc.is_alive() or self.stopping.is_set():
                    continue
                t = time.monotonic()
                recent = [x for x in self.exits.get(name, []) if t - x < RESTART_WINDOW_S]
                self.exits[name] = [*recent, t]
                how = _exit(proc.exitcode)
                if len(recent) >= MAX_RESTARTS:
                    raise CabbieError(
                        f"serve --workers: the {name} process exited {len(recent) + 1} times "
                        f"within {RESTART_WINDOW_S:g} s (last: {how}); stopping"
                    )
                self.say(f"the {name} process (pid {proc.pid}) exited ({how}); starting it again")
                self._start(name)

    def stop(self) -> None:
        """Stop every process (SIGTERM: uvicorn's clean shutdown; killed after 10 s)."""
        self.stopping.set()
        for proc in self.procs.values():
            if proc.is_alive():
                proc.terminate()
        deadline = time.monotonic() + 10
        for proc in self.procs.values():
            proc.join(max(0.0, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join()
        shutil.rmtree(self.folder, ignore_errors=True)


def _exit(code: int | None) -> str:
    if code is not None and code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit code {code}"


def serve_workers(
    run: Path,
    sock: socket.socket,
    *,
    workers: int,
    token: str | None,
    snapshot_every: int,
    threads: int,
    say: Callable[[str], None],
    announce: Callable[[str], None],
) -> None:
    """Serve ``run`` live with ``workers`` route workers on ``sock`` until Ctrl-C or SIGTERM
    (``announce``: told the processes' pids once they all serve; ``say``: a process that
    exited and was started again)."""
    sup = Supervisor(
        run,
        sock,
        workers=workers,
        token=token,
        snapshot_every=snapshot_every,
        threads=threads,
        say=say,
    )

    def stop(signum: int, frame: Any) -> None:
        sup.stopping.set()

    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        sup.start()
        announce(", ".join(f"{name} pid {p.pid}" for name, p in sup.procs.items()))
        sup.watch()
    finally:
        sup.stop()
        for s, handler in old.items():
            signal.signal(s, handler)


__all__ = ["MAX_RESTARTS", "Supervisor", "ingest_process", "route_process", "serve_workers"]
