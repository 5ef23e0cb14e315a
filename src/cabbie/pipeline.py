"""The main job, end to end: built-in city -> ingest -> forecasts -> VINs -> evaluation.

``cabbie demo`` runs it with small presets (minutes on two cores), ``cabbie reproduce`` with the
paper's (Table I forecaster, Table III VIN: 200 epochs). A stage is skipped only when its own
record (``stage.json``: a fingerprint of its settings and input artifacts) matches what it would
do now, so an interrupted run picks up where it stopped, a changed setting redoes what depends
on it, and the neural stages resume from their own checkpoints.

The forecasts and trainings are :class:`Step` s with the steps they need. With ``workers`` 1
they run one after another in this process (torch's default threads, progress bars); with more,
each in a process of its own with one thread (torch, BLAS), as many at a time as there are
workers, a step starting once the steps it needs are done. On two cores two one-thread
trainings side by side beat one on two threads, and stay fast when other jobs share the machine
(two-thread torch processes that share cores spin: docs/results.md, "Performance").
"""

from __future__ import annotations

import multiprocessing
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from cabbie.evaluation.job import evaluate, evaluate_done
from cabbie.forecast.job import forecast_done, forecast_resumable, run_forecast
from cabbie.maxent.train import maxent_done, model_name, train_maxent
from cabbie.presets import PipelineConfig
from cabbie.progress import Progress
from cabbie.run import Run, fingerprint
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.vin.train import resumable, train, train_done, vin_name

Say = Callable[[str], None]


@dataclass(frozen=True)
class Step:
    """One forecast or training: its name, the steps it needs done first, whether it is done
    (its output made with the same settings and inputs) and what runs it, both top-level
    functions of ``args`` (picklable, so a worker process can run it; ``run`` also takes
    ``progress=``)."""

    name: str
    needs: tuple[str, ...]
    done: Callable[..., bool]
    run: Callable[..., object]
    args: tuple[Any, ...]


def forecast_is_done(out: Path, name: str, settings: dict[str, Any]) -> bool:
    return forecast_done(out, name, **settings)


def forecast_step(
    out: Path, name: str, settings: dict[str, Any], progress: Progress | None
) -> None:
    """Run forecast ``name``, resuming from its checkpoints where they match."""
    resume = forecast_resumable(out, name, **settings)
    run_forecast(out, name, resume=resume, progress=progress, **settings)


def vin_is_done(out: Path, kind: str, vin: dict[str, Any]) -> bool:
    return train_done(out, kind, **vin)


def vin_step(out: Path, kind: str, vin: dict[str, Any], progress: Progress | None) -> None:
    """Train a VIN, resuming from its checkpoint where it matches."""
    train(out, kind, resume=resumable(out, kind, **vin), progress=progress, **vin)


def maxent_is_done(out: Path, me: dict[str, Any]) -> bool:
    return maxent_done(out, **me)


def maxent_step(out: Path, me: dict[str, Any], progress: Progress | None) -> None:
    """Fit MaxEnt IRL."""
    train_maxent(out, progress=progress, **me)


def pipeline_steps(out: Path, cfg: PipelineConfig) -> list[Step]:
    """Return the forecasts and trainings of ``cfg`` in its order; with workers, the longest
    chain first (the LSTM forecast, then the soft VINs on it), so the last step ends soonest."""
    fc: dict[str, Any] = {"preset": cfg.forecast_preset, "epochs": cfg.forecast_epochs}
    forecasts, vins = list(cfg.forecasts), list(cfg.vins)
    if cfg.workers > 1:
        forecasts.sort(key=lambda name: name != "lstm")
        vins.sort(key=lambda v: (v[2] != "soft", v[1] != "lstm"))
    steps = [
        Step(f"forecast {name}", (), forecast_is_done, forecast_step, (out, name, fc))
        for name in forecasts
    ]
    for kind, forecast, planner in vins:
        for seed in range(cfg.seeds if planner != "learned" else cfg.learned_seeds):
            vin: dict[str, Any] = {
                "forecast": forecast,
                "preset": cfg.vin_preset,
                "epochs": cfg.vin_epochs,
                "seed": seed,
                "score_routes": False,
                "planner": planner,
            }
            needs = (f"forecast {forecast}",) if forecast in cfg.forecasts else ()
            name = f"train {vin_name(kind, forecast, seed, planner)}"
            steps.append(Step(name, needs, vin_is_done, vin_step, (out, kind, vin)))
    if cfg.maxent:
        me: dict[str, Any] = {"epochs": cfg.maxent_epochs, "seed": 0}
        steps.append(Step(f"train {model_name(0)}", (), maxent_is_done, maxent_step, (out, me)))
    return steps


def run_pipeline(
    out: Path,
    cfg: PipelineConfig,
    *,
    progress: Progress | None = None,
    say: Say = print,
) -> dict[str, Any]:
    """Run every stage into ``out``; return the evaluation results (see evaluation.job)."""
    t_all = time.perf_counter()
    run = Run(out)
    city = CityConfig.with_regime(
        cfg.regime,
        days=cfg.days,
        trips_per_day=cfg.trips_per_day,
        grid_size=cfg.grid,
        seed=cfg.city_seed,
    )
    city_fp = fingerprint({"city": city.settings()})
    if cfg.city:
        if run.stage_done(run.truth_dir, city_fp):
            say("built-in city + ingest: done before with the same settings and inputs, kept")
        else:
            t, cpu = time.perf_counter(), time.process_time()
            simulate_city(city, out, progress=progress)
            run.mark_done(run.truth_dir, city_fp, stage="city")
            secs, cpus = time.perf_counter() - t, time.process_time() - cpu
            say(f"built-in city + ingest: {secs:.0f} s ({cpus:.0f} s CPU)")
    else:
        run.read_manifest()  # an ingested run, or a clear error
    run_steps(pipeline_steps(out, cfg), workers=cfg.workers, progress=progress, say=say)
    t, cpu = time.perf_counter(), time.process_time()
    if evaluate_done(out):
        say("evaluate: done before with the same settings and inputs, kept")
        results: dict[str, Any] = Run(out).read_results()
    else:
        results = evaluate(out, progress=progress)
        secs, cpus = time.perf_counter() - t, time.process_time() - cpu
        say(f"evaluate: {secs:.0f} s ({cpus:.0f} s CPU)")
    say(f"all stages: {time.perf_counter() - t_all:.0f} s")
    return results


def run_steps(steps: list[Step], *, workers: int, progress: Progress | None, say: Say) -> None:
    """Run the steps not done yet, each once the steps it needs are (whether a step is done is
    asked then: what it needs may just have changed): in this process with ``workers`` 1, else
    up to ``workers`` at a time, each in a one-thread process of its own (no progress bars: a
    line when a step starts and one when it ends)."""
    kept = "done before with the same settings and inputs, kept"
    if workers <= 1:
        for step in steps:
            if step.done(*step.args):
                say(f"{step.name}: {kept}")
                continue
            t, cpu = time.perf_counter(), time.process_time()
            step.run(*step.args, progress=progress)
            say(_took(step, time.perf_counter() - t, time.process_time() - cpu))
        return
    pending, running = list(steps), dict[Future[tuple[float, float]], Step]()
    finished: set[str] = set()
    to_run: set[str] = set()  # ready, not done: waiting for a worker

    def launch(pool: ProcessPoolExecutor) -> None:
        ready = [s for s in pending if finished.issuperset(s.needs)]
        while ready:
            step = ready.pop(0)
            if step.name not in to_run and step.done(*step.args):
                pending.remove(step)
                finished.add(step.name)
                say(f"{step.name}: {kept}")
                ready = [s for s in pending if finished.issuperset(s.needs)]
                continue
            to_run.add(step.name)
            if len(running) < workers:
                pending.remove(step)
                running[pool.submit(_one_thread_step, step.run, step.args)] = step
                say(f"{step.name}: started")

    context = multiprocessing.get_context("spawn")  # no fork of a process holding torch threads
    with one_thread_children(), ProcessPoolExecutor(workers, mp_context=context) as pool:
        while True:
            launch(pool)
            if not running:
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                step = running.pop(future)
                say(_took(step, *future.result()))
                finished.add(step.name)
    if pending:
        missing = sorted({n for s in pending for n in s.needs} - finished)
        raise RuntimeError(f"steps wait for steps not in the job: {missing}")


@contextmanager
def one_thread_children() -> Iterator[None]:
    """Set one thread for OpenMP, MKL and OpenBLAS in the environment that worker processes
    start with (read when their libraries load), and restore it afterwards."""
    names = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
    before = {n: os.environ.get(n) for n in names}
    os.environ.update(dict.fromkeys(names, "1"))
    try:
        yield
    finally:
        for n, v in before.items():
            if v is None:
                os.environ.pop(n, None)
            else:
                os.environ[n] = v


def _took(step: Step, seconds: float, cpu: float) -> str:
    """Return a finished step's line: wall time, and CPU time (its share of a busy machine)."""
    return f"{step.name}: {seconds:.0f} s ({cpu:.0f} s CPU)"


def _one_thread_step(run: Callable[..., object], args: tuple[Any, ...]) -> tuple[float, float]:
    """Run one step in a worker process on one torch thread; return its wall and CPU seconds."""
    torch.set_num_threads(1)
    t, cpu = time.perf_counter(), time.process_time()
    run(*args, progress=None)
    return time.perf_counter() - t, time.process_time() - cpu
