"""A Spark standalone cluster on this machine: a master and workers started from pyspark's own
``spark-class`` (the scripts that ship with it), for the cluster tests and ``bench/spark.py``.

Each process is started here, so its id is known: :meth:`LocalCluster.kill_worker` kills one
worker and the executors it launched (a machine lost mid-job), :meth:`LocalCluster.stop` ends
every process that is left.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import IO

import pyspark
from pyspark.sql import SparkSession

import cabbie
from cabbie.ingest.spark import SparkError, spark_session

HOST = "127.0.0.1"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind((HOST, 0))
        port: int = s.getsockname()[1]
        return port


def _kill(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError):  # it may have ended already
        os.kill(pid, signal.SIGKILL)


def descendants(pid: int) -> list[int]:
    """Return the ids of every process below ``pid`` (children first), from /proc."""
    parent: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parent[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, frontier = [], [pid]
    while frontier:
        kids = [p for p, pp in parent.items() if pp in frontier]
        found += kids
        frontier = kids
    return found


class LocalCluster:
    """A standalone master and ``workers`` workers of ``cores`` cores each, on localhost."""

    def __init__(self, work: Path, workers: int = 2, *, cores: int = 1, memory: str = "1g"):
        self.work, self.n_workers, self.cores, self.memory = work, workers, cores, memory
        self.port, self.ui_port = _free_port(), _free_port()
        self.master: subprocess.Popen[bytes] | None = None
        self.workers: list[subprocess.Popen[bytes]] = []
        self._logs: list[IO[bytes]] = []
        spark_home = Path(pyspark.__file__).parent
        self._spark_class = str(spark_home / "bin" / "spark-class")
        here = str(Path(cabbie.__file__).resolve().parents[1])
        self.env = {
            **os.environ,
            "SPARK_HOME": str(spark_home),
            "SPARK_LOCAL_IP": HOST,
            "PYSPARK_PYTHON": sys.executable,
            "PYTHONPATH": os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p),
        }

    @property
    def url(self) -> str:
        """Return the master's URL (``--master``)."""
        return f"spark://{HOST}:{self.port}"

    def __enter__(self) -> LocalCluster:
        self.work.mkdir(parents=True, exist_ok=True)
        try:
            self.master = self._start(
                "master",
                "org.apache.spark.deploy.master.Master",
                ["--host", HOST, "--port", str(self.port), "--webui-port", str(self.ui_port)],
            )
            self._wait(lambda: self._alive_workers() >= 0, "the master")
            for i in range(self.n_workers):
                self.workers.append(self._start_worker(i))
            self._wait(lambda: self._alive_workers() == self.n_workers, "the workers")
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _start_worker(self, i: int) -> subprocess.Popen[bytes]:
        args = ["--host", HOST, "--cores", str(self.cores), "--memory", self.memory]
        args += ["--work-dir", str(self.work / f"worker-{i}"), "--webui-port", "0", self.url]
        return self._start(f"worker-{i}", "org.apache.spark.deploy.worker.Worker", args)

    def _start(self, name: str, cls: str, args: list[str]) -> subprocess.Popen[bytes]:
        log = open(self.work / f"{name}.log", "wb")  # noqa: SIM115 - closed by stop()
        self._logs.append(log)
        return subprocess.Popen(
            [self._spark_class, cls, *args], env=self.env, stdout=log, stderr=log
        )

    def _alive_workers(self) -> int:
        """Return the master's count of alive workers (-1: it does not answer yet)."""
        try:
            url = f"http://{HOST}:{self.ui_port}/json/"
            with urllib.request.urlopen(url, timeout=2) as r:
                return int(json.load(r).get("aliveworkers", 0))
        except (OSError, ValueError):
            return -1

    def _wait(self, ready: Callable[[], bool], what: str, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while not ready():
            if time.monotonic() > deadline:
                raise SparkError(f"{what} of the local Spark cluster did not start: {self.work}")
            time.sleep(0.5)

    def session(self) -> SparkSession:
        """Return a session on this cluster (executors of 768 MB, the driver on localhost)."""
        os.environ["SPARK_LOCAL_IP"] = HOST
        return spark_session(
            self.url,
            conf={"spark.driver.host": HOST, "spark.executor.memory": "768m"},
        )

    def kill_worker(self, i: int) -> list[int]:
        """SIGKILL worker ``i`` and the executors below it; return the ids killed."""
        pid = self.workers[i].pid
        killed = [*descendants(pid), pid]
        for p in killed:
            _kill(p)
        self.workers[i].wait()
        return killed

    def stop(self) -> None:
        """End the workers (and their executors), then the master."""
        for proc in [*self.workers, *([self.master] if self.master else [])]:
            if proc.poll() is not None:
                continue
            below = descendants(proc.pid)
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            for p in below:  # executors normally leave with their worker
                _kill(p)
        for log in self._logs:
            log.close()
