"""The main job, end to end: built-in city -> ingest -> forecasts -> VINs -> evaluation.

``cabbie demo`` runs it with small presets (minutes on two cores), ``cabbie reproduce`` with the
paper's (Table I forecaster, Table III VIN: 200 epochs). A stage is skipped only when its own
record (``stage.json``: a fingerprint of its settings and input artifacts) matches what it would
do now, so an interrupted run picks up where it stopped, a changed setting redoes what depends
on it, and the neural stages resume from their own checkpoints.

The forecasts and trainings are stages (``stages.Stage``: a spec bound to the run), each a
:class:`Step` with the steps it needs. With ``workers`` 1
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
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch

from cabbie.evaluation.job import evaluate, evaluate_done
from cabbie.forecast.job import ForecastStage
from cabbie.forecast.settings import ForecastSettings, ForecastSpec
from cabbie.maxent.train import MaxEntStage
from cabbie.presets import PipelineConfig, router_spec
from cabbie.progress import Progress
from cabbie.run import Run, fingerprint
from cabbie.simulate.city import CityConfig
from cabbie.simulate.scenario import simulate_city
from cabbie.specs import MAXENT, MaxEntSpec
from cabbie.stages import Stage, is_done, run_stage
from cabbie.vin.train import VINStage

Say = Callable[[str], None]


@dataclass(frozen=True)
class Step:
    """One stage of the job and the steps (labels) it needs done first; the stage is picklable,
    so a worker process can run it."""

    stage: Stage
    needs: tuple[str, ...] = ()


def pipeline_steps(out: Path, cfg: PipelineConfig) -> list[Step]:
    """Return the forecasts and trainings of ``cfg`` in its order; with workers, the longest
    chain first (the LSTM forecast, then the soft VINs on it), so the last step ends soonest."""
    run = Run(out)
    fc = ForecastSettings(preset=cfg.forecast_preset, epochs=cfg.forecast_epochs)
    forecasts, vins = list(cfg.forecasts), cfg.vin_specs()
    if cfg.workers > 1:
        forecasts.sort(key=lambda name: name != "lstm")
        vins.sort(key=lambda v: (v.planner != "soft", v.forecast != "lstm"))
    steps = [Step(ForecastStage.of(run, ForecastSpec(name, fc))) for name in forecasts]
    for spec in vins:
        needs = (f"forecast {spec.forecast}",) if spec.forecast in cfg.forecasts else ()
        steps.append(Step(VINStage.of(run, spec), needs))
    if cfg.maxent:
        me = router_spec(MAXENT)
        assert isinstance(me, MaxEntSpec)
        steps.append(Step(MaxEntStage.of(run, replace(me, epochs=cfg.maxent_epochs))))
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
            if is_done(step.stage):
                say(f"{step.stage.label}: {kept}")
                continue
            t, cpu = time.perf_counter(), time.process_time()
            run_stage(step.stage, progress)
            say(_took(step, time.perf_counter() - t, time.process_time() - cpu))
        return
    pending, running = list(steps), dict[Future[tuple[float, float]], Step]()
    finished: set[str] = set()
    to_run: set[str] = set()  # ready, not done: waiting for a worker

    def launch(pool: ProcessPoolExecutor) -> None:
        ready = [s for s in pending if finished.issuperset(s.needs)]
        while ready:
            step = ready.pop(0)
            label = step.stage.label
            if label not in to_run and is_done(step.stage):
                pending.remove(step)
                finished.add(label)
                say(f"{label}: {kept}")
                ready = [s for s in pending if finished.issuperset(s.needs)]
                continue
            to_run.add(label)
            if len(running) < workers:
                pending.remove(step)
                running[pool.submit(_one_thread_step, step.stage)] = step
                say(f"{label}: started")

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
                finished.add(step.stage.label)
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
    return f"{step.stage.label}: {seconds:.0f} s ({cpu:.0f} s CPU)"


def _one_thread_step(stage: Stage) -> tuple[float, float]:
    """Run one stage in a worker process on one torch thread; return its wall and CPU seconds."""
    torch.set_num_threads(1)
    t, cpu = time.perf_counter(), time.process_time()
    run_stage(stage)
    return time.perf_counter() - t, time.process_time() - cpu
