"""The ``cabbie`` command line (Typer + Rich)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)
from rich.table import Table
from typer import _click
from typer.core import TyperGroup

from cabbie.errors import CabbieError
from cabbie.forecast.settings import (
    FORECASTER_NAMES,
    PRESETS,
    ForecastSettings,
    ForecastSpec,
    parse_models,
)
from cabbie.grid import PRESETS as BBOX_PRESETS
from cabbie.ingest.config import IngestConfig, parse_duration, parse_holidays, parse_hours
from cabbie.ingest.formats import FORMATS
from cabbie.presets import EXPERIMENTS, PIPELINES
from cabbie.run import RunError, claim_run, read_manifest
from cabbie.specs import NETWORKS, VIN_PRESETS, MaxEntSpec, VINSpec
from cabbie.summary import print_summary

if TYPE_CHECKING:
    from cabbie.ingest.job import IngestRequest

# The CLI is thin: a command imports the stages it runs inside its function, so `cabbie --help`
# and `cabbie ingest` load no model stack (torch, scikit-learn, matplotlib; tests/
# test_architecture.py checks the import closure).
console = Console()
err = Console(stderr=True, soft_wrap=True)


class _Commands(TyperGroup):
    """Every command runs inside this: a user error (``CabbieError``: bad input, a missing stage,
    a bad setting) prints one line and exits 2; anything else is a bug and keeps its traceback."""

    def invoke(self, ctx: _click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except CabbieError as exc:
            err.print(f"[bold red]error:[/] {exc}")
            raise typer.Exit(code=2) from None


app = typer.Typer(
    cls=_Commands,
    help="cabbie: learn to route like an experienced taxi driver.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)
simulate_app = typer.Typer(help="Generate data to run cabbie on.", no_args_is_help=True)
_DEMO = PIPELINES["demo"]
_INGEST = IngestConfig()  # the CLI's defaults are the dataclass's, written once


_NETWORK_HELP = (
    "grid (the paper's cells; the default, so Table IV stays reproducible) or roads (the run's "
    "road network: `cabbie roads` + `cabbie match` first)."
)


def _minutes(seconds: float) -> str:
    """Return a duration as the CLI writes it (``20min``)."""
    return f"{seconds / 60:g}min"


app.add_typer(simulate_app, name="simulate")
_FORCE_HELP = "Replace a run of another kind or other settings in OUT (refused without it)."


def _check_engine(engine: str, master: str | None) -> None:
    if engine not in ("duckdb", "spark"):
        raise CabbieError(f"--engine {engine!r}: choose duckdb or spark")
    if master is not None and engine != "spark":
        raise CabbieError("--master is for --engine spark")


def _spark_extra(exc: ImportError) -> CabbieError:
    return CabbieError(f"--engine spark needs the spark extra ({exc}): pip install 'cabbie[spark]'")


def _ingest(
    req: IngestRequest, *, force: bool, engine: str = "duckdb", master: str | None = None
) -> None:
    _check_engine(engine, master)
    with Progress(
        TextColumn("[bold]ingest[/]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=err,
        transient=True,
    ) as bar:
        task = bar.add_task("rows", total=None)

        def tick(what: str, done: int, total: int) -> None:  # ("rows" or "tasks", done, total)
            bar.update(task, completed=done, total=total, description=what)

        if engine == "spark":
            try:  # the `spark` extra; importing it costs a second, so only here
                from cabbie.ingest.spark import DEFAULT_MASTER, run_spark_ingest
            except ImportError as exc:
                raise _spark_extra(exc) from None
            manifest = run_spark_ingest(
                req, master=master or DEFAULT_MASTER, force=force, progress=tick
            )
        else:
            from cabbie.ingest.job import run_ingest

            manifest = run_ingest(req, force=force, progress=tick)
    print_summary(manifest, console)
    console.print(
        f"wrote [bold]{req.out}[/] (manifest.json, points, rejects, trips, moves, ttm.npz, demos)"
    )


@app.command()
def ingest(
    input: Annotated[
        Path,
        typer.Argument(help="File, directory or zip to read (literally; see --glob)."),
    ],
    out: Annotated[Path, typer.Option("--out", help="Run directory to write.")],
    fmt: Annotated[str, typer.Option("--format", help=f"One of {', '.join(FORMATS)}.")] = "csv",
    grid: Annotated[str, typer.Option(help="ROWSxCOLS.")] = "20x20",
    bbox: Annotated[
        str,
        typer.Option(
            help=f"Preset ({', '.join(BBOX_PRESETS)}), "
            "'minlon,minlat,maxlon,maxlat' "
            "or 'data' (the data's own 0.1-99.9% extent); default: the format's city ("
            + ", ".join(f"{n} {r.bbox}" for n, r in FORMATS.items() if r.bbox)
            + "), else 'data'.",
            show_default=False,
        ),
    ] = "",
    slot: Annotated[str, typer.Option(help="Slot length, e.g. 20min.")] = _minutes(_INGEST.slot_s),
    hours: Annotated[str, typer.Option(help="Local hours kept, START-END.")] = "-".join(
        f"{h:g}" for h in _INGEST.hours
    ),
    all_days: Annotated[bool, typer.Option("--all-days", help="Keep weekends too.")] = False,
    holidays: Annotated[
        str,
        typer.Option(
            help="Local dates dropped from a weekday run, comma-separated (e.g. 2008-05-26)."
        ),
    ] = "",
    tz: Annotated[
        str | None,
        typer.Option(
            help="Local time zone (IANA); default: the format's city ("
            + ", ".join(f"{n} {r.tz}" for n, r in FORMATS.items() if r.tz)
            + "); required for a format of no city (csv, parquet)."
        ),
    ] = None,
    columns: Annotated[
        str,
        typer.Option(
            help="csv/parquet column mapping: vehicle=...,time=...,lon=...,lat=...[,occupied=...]"
            "[,trip=...] (an error with the other formats, whose columns are fixed)."
        ),
    ] = "",
    max_speed: Annotated[
        float, typer.Option(help="Implausible speed, km/h.")
    ] = _INGEST.max_speed_kmh,
    gap: Annotated[str, typer.Option(help="A longer gap between fixes ends a trip.")] = _minutes(
        _INGEST.gap_s
    ),
    stay: Annotated[str, typer.Option(help="Standing still this long splits a trip.")] = _minutes(
        _INGEST.stay_s
    ),
    min_cells: Annotated[
        int, typer.Option(help="Drop trips visiting fewer cells.")
    ] = _INGEST.min_cells,
    all_trips: Annotated[
        bool, typer.Option("--all-trips", help="With an occupancy flag, keep the empty trips too.")
    ] = False,
    ttm_stat: Annotated[str, typer.Option(help="mean, median or trimmed.")] = _INGEST.ttm_stat,
    glob: Annotated[
        bool,
        typer.Option(
            "--glob",
            help="INPUT is a pattern (*, ?, [...], ** for any depth; quote it from the shell): "
            "read every matching file. Without it, INPUT is one path read literally.",
        ),
    ] = False,
    force: Annotated[
        bool,
        typer.Option("--force", help="Redo every stage (and ingest over a simulated city's run)."),
    ] = False,
    engine: Annotated[
        str,
        typer.Option(
            help="duckdb (one machine) or spark (Apache Spark, the `spark` extra: the same "
            "artifacts, computed on a cluster)."
        ),
    ] = "duckdb",
    master: Annotated[
        str | None,
        typer.Option(
            help="--engine spark: the Spark master, local[N] (N cores here; default local[*]) "
            "or spark://HOST:PORT (a standalone cluster; input and --out on a filesystem "
            "every worker sees)."
        ),
    ] = None,
) -> None:
    """Read raw GPS fixes and write a run: cleaned points, rejects, trips, moves, maps, demos."""
    if engine == "duckdb":  # this process ends with the ingest (pandas out, memory reused)
        from cabbie.ingest.lean import lean_process

        lean_process()
    from cabbie.ingest.job import IngestRequest
    from cabbie.ingest.readers import parse_columns, tz_for

    cfg = IngestConfig(
        tz=tz_for(fmt, tz),
        slot_s=parse_duration(slot),
        hours=parse_hours(hours),
        weekdays_only=not all_days,
        holidays=parse_holidays(holidays),
        max_speed_kmh=max_speed,
        gap_s=parse_duration(gap),
        stay_s=parse_duration(stay),
        min_cells=min_cells,
        occupied_only=not all_trips,
        ttm_stat=ttm_stat,  # type: ignore[arg-type]
    )
    req = IngestRequest(
        fmt=fmt,
        input=input,
        out=out,
        bbox=bbox,
        size=grid,
        columns=parse_columns(columns) if columns else {},
        cfg=cfg,
        glob=glob,
    )
    claim_run(out, "ingest", None, force=force)
    _ingest(req, force=force, engine=engine, master=master)
    if req.bbox == "data" and not bbox:
        console.print(
            f"--format {fmt} implies no city: the grid covers the data's own extent "
            "(the 0.1-99.9% box; --bbox sets another)"
        )


@app.command()
def info(run: Annotated[Path, typer.Argument(help="Run directory.")]) -> None:
    """Print the summary of an ingested run."""
    manifest = read_manifest(run)
    try:
        print_summary(manifest, console)
    except KeyError as exc:
        raise RunError(f"{run / 'manifest.json'}: incomplete manifest (no {exc})") from None


@simulate_app.command("sample")
def simulate_sample(
    out: Annotated[Path, typer.Option("--out", help="Parquet file to write.")],
    fixes: Annotated[int, typer.Option(help="Number of fixes.")] = 200_000,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
) -> None:
    """Write a generated fleet sample (vehicle_id, ts, lon, lat, occupied) as Parquet."""
    from cabbie.simulate.sample import write_sample

    n = write_sample(out, fixes, seed=seed)
    console.print(f"wrote {n:,} fixes to [bold]{out}[/]")


@simulate_app.command("city")
def simulate_city_cmd(
    out: Annotated[Path, typer.Option("--out", help="Run directory to write.")],
    days: Annotated[int, typer.Option(help="Weekdays to simulate.")] = 21,
    trips_per_day: Annotated[int, typer.Option(help="Trips per day.")] = 2400,
    grid: Annotated[str, typer.Option(help="ROWSxCOLS.")] = "20x20",
    seed: Annotated[int, typer.Option(help="Random seed (the scenario is deterministic).")] = 0,
    naive_share: Annotated[
        float, typer.Option(help="Share of drivers routing on current traffic only.")
    ] = 0.2,
    regime: Annotated[
        str, typer.Option(help="Traffic: calm, default (the demo city) or volatile.")
    ] = "default",
    no_report: Annotated[
        bool, typer.Option("--no-report", help="Skip the scenario report.")
    ] = False,
    force: Annotated[bool, typer.Option("--force", help=_FORCE_HELP)] = False,
) -> None:
    """Simulate the built-in city: GPS fixes and true maps, ingested into RUN, with a report."""
    _simulate_city(
        out,
        force=force,
        days=days,
        trips_per_day=trips_per_day,
        grid=grid,
        seed=seed,
        naive_share=naive_share,
        regime=regime,
        report=not no_report,
    )


def _simulate_city(
    out: Path, *, report: bool = True, force: bool = False, **kwargs: object
) -> None:
    from cabbie.grid import parse_size
    from cabbie.simulate.city import CityConfig
    from cabbie.simulate.scenario import simulate_city

    grid = parse_size(str(kwargs.pop("grid", "20x20")))
    cfg = CityConfig.with_regime(str(kwargs.pop("regime", "default")), grid_size=grid, **kwargs)
    if cfg.days < 1 or cfg.trips_per_day < 1:
        raise CabbieError(f"--days {cfg.days} and --trips-per-day {cfg.trips_per_day} must be >= 1")
    with _bars() as tick:
        summary = simulate_city(cfg, out, progress=tick, report=report, force=force)
    console.print(
        f"simulated {summary['trips']:,} trips, {summary['fixes']:,} GPS fixes over "
        f"{cfg.days} weekdays ({summary['seconds']:.1f} s); truth in {out / 'truth'}"
    )
    print_summary(read_manifest(out), console)
    if report:
        _print_scenario(summary["report"], out)


@simulate_app.command("sumo")
def simulate_sumo_cmd(
    out: Annotated[Path, typer.Option("--out", help="Run directory to write.")],
    city: Annotated[
        str,
        typer.Option(
            help="spider (a ring-and-radial city) or sf (northern San Francisco from "
            "OpenStreetMap: ../shared/data/osm-sf, or --net); sets the net, time zone and demand."
        ),
    ] = "spider",
    net: Annotated[
        str | None,
        typer.Option(help="A .net.xml / .osm file instead of the city's net ('spider': its own)."),
    ] = None,
    days: Annotated[int, typer.Option(help="Weekdays to simulate (08-20).")] = 15,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    micro: Annotated[bool, typer.Option("--micro", help="Microscopic, not mesoscopic.")] = False,
    background: Annotated[
        int | None, typer.Option(help="Background vehicles a day (spider 44000, sf 12000).")
    ] = None,
    fares: Annotated[
        int | None,
        typer.Option(help="Taxi fares (the demonstrations) a day (spider 2400, sf 1000)."),
    ] = None,
    grid: Annotated[str, typer.Option(help="ROWSxCOLS over the city's bbox.")] = "20x20",
    hours: Annotated[
        str,
        typer.Option(
            help="START-END: the local hours simulated each day (e.g. 8-11): a cut of the "
            "08-20 weekday, whose trips outside them are not simulated."
        ),
    ] = "8-20",
    spider: Annotated[
        str, typer.Option(help="ARMSxRINGS of the spider city (every 3rd arm an arterial).")
    ] = "12x8",
    force: Annotated[bool, typer.Option("--force", help=_FORCE_HELP)] = False,
) -> None:
    """Simulate a SUMO city (needs the `sumo` extra): taxi GPS and true maps, ingested into RUN;
    days already simulated in RUN with the same settings are kept."""
    from cabbie.grid import parse_size
    from cabbie.simulate.sumo.tools import require_sumo

    require_sumo()
    from cabbie.simulate.sumo.config import city_config
    from cabbie.simulate.sumo.scenario import simulate_sumo

    given = {"background_per_day": background, "fares_per_day": fares}
    arms, rings = _pair(spider, "--spider", "12x8", int, "x")
    if (arms, rings) != (12, 8):
        given.update(spider_arms=arms, spider_rings=rings)
    cfg = city_config(
        city,
        net=net,
        days=days,
        seed=seed,
        micro=micro,
        grid_size=parse_size(grid),
        hours=_pair(hours, "--hours", "8-11", float, "-"),
        **{k: v for k, v in given.items() if v is not None},
    )
    with _bars() as tick:
        s = simulate_sumo(
            cfg, out, progress=tick, say=lambda m: err.print(f"[dim]{m}[/]"), force=force
        )
    console.print(
        f"simulated {s['fares']:,} taxi fares ({s['fixes']:,} GPS fixes) among "
        f"{s['background_vehicles']:,} background vehicles over {days} weekdays, {s['model']}: "
        f"{s['vehicle_updates_per_s']:,.0f} vehicle-updates/s; truth in {out / 'truth'}"
    )
    p, g = s["predictors"], s["gps_vs_truth"]
    console.print(
        f"true maps, peak / off-peak: slot-to-slot change {_share(p['slot_change_peak'])} / "
        f"{_share(p['slot_change_offpeak'])}, error of the 4-day mean "
        f"{_share(p['ha4_error_peak'])} / {_share(p['ha4_error_offpeak'])}; GPS maps cover "
        f"{_share(g['coverage'])} of the true entries (median GPS / truth {g['ratio_median']:.2f})"
    )
    print_summary(read_manifest(out), console)


def _pair(text: str, option: str, example: str, kind: type, sep: str) -> tuple[Any, Any]:
    """Return ``A<sep>B`` as two numbers of ``kind``; CabbieError naming ``option`` if not."""
    try:
        a, b = (kind(x) for x in text.split(sep))
    except ValueError:
        raise CabbieError(f"{option} {text}: need two numbers like {example}") from None
    return a, b


def _print_scenario(rep: dict[str, Any], out: Path) -> None:
    p, h = rep["predictors"], rep["headroom"]
    table = Table(title="scenario: is the prediction question real?")
    table.add_column("over slots")
    table.add_column("peak", justify="right")
    table.add_column("off-peak", justify="right")
    for label, key in (
        ("true map change, slot to slot", "slot_change"),
        ("error of 'copy current slot'", "copy_current_error"),
        ("error of 'mean of 4 prior days'", "ha4_error"),
    ):
        table.add_row(label, f"{100 * p[key + '_peak']:.1f}%", f"{100 * p[key + '_offpeak']:.1f}%")
    console.print(table)
    console.print(
        f"headroom ({h['cases']} peak trips): Dijkstra on the departure map is "
        f"{_share(h['dijkstra_departure_map_slower_mean'])} slower than the time-dependent "
        f"optimum; experienced drivers {_share(h['experienced_driver_slower_mean'])}, naive "
        f"{_share(h['naive_driver_slower_mean'])}"
    )
    full = rep["gps_vs_truth"][-1]
    console.print(
        f"GPS-built maps vs truth: coverage {100 * full['coverage']:.1f}%, mean relative "
        f"error {100 * full['rel_error_mean']:.1f}% (median "
        f"{100 * full['rel_error_median']:.1f}%); report: {out / 'report' / 'scenario.md'}"
    )


def _share(x: float | None) -> str:
    """Return ``x`` as a percentage; '-' where the city has no such driver (--naive-share 0)."""
    return "-" if x is None else f"{100 * x:.1f}%"


_FORECAST = ForecastSettings()  # the forecast command's defaults


@app.command()
def forecast(
    run: Annotated[Path, typer.Option("--run", help="Run directory (with ttm.npz).")],
    model: Annotated[
        str,
        typer.Option(help=f"{', '.join(FORECASTER_NAMES)}, a comma-separated list, or all."),
    ] = "ha",
    preset: Annotated[
        str, typer.Option(help=f"Neural presets: {', '.join(PRESETS)}.")
    ] = _FORECAST.preset,
    m: Annotated[int, typer.Option(help="Days of history per sample.")] = _FORECAST.m,
    folds: Annotated[
        int,
        typer.Option(
            help="Folds for out-of-sample training-day forecasts; 0: the test days only "
            "(Table II of a slow model; no VIN can train on it).",
        ),
    ] = _FORECAST.folds,
    epochs: Annotated[
        int | None, typer.Option(help="Override the preset's epochs.")
    ] = _FORECAST.epochs,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from checkpoints.")] = False,
    horizon: Annotated[
        int,
        typer.Option(
            help="Slots ahead: a forecast of slot s knows the day's slots up to s - horizon "
            "(folder <model>-h<horizon> past 1)."
        ),
    ] = _FORECAST.horizon,
    network: Annotated[
        str,
        typer.Option(
            help=f"{' or '.join(NETWORKS)}: the grid's maps (RUN/ttm.npz) or the road "
            "segments' (RUN/roads/etm.npz, after `cabbie match`; convlstm needs the grid)."
        ),
    ] = "grid",
) -> None:
    """Forecast the next traverse-time maps; write RUN/forecast/<model>/ and Table II
    (RUN/roads/forecast/ with --network roads)."""
    from cabbie.forecast.job import forecast_root, load_metrics, run_forecast

    settings = ForecastSettings(m=m, preset=preset, epochs=epochs, folds=folds, horizon=horizon)
    specs = [ForecastSpec(n, settings, network) for n in parse_models(model, network)]
    for spec in specs:
        with _bars() as tick:
            run_forecast(run, spec, resume=resume, progress=tick)
    _print_forecasts(load_metrics(run, network))
    console.print(
        f"wrote {forecast_root(run, network)} (table.md, <model>/forecast.npz, metrics.json)"
    )


@contextmanager
def _bars() -> Iterator[Callable[[str, int, int], None]]:
    """Yield ``tick(stage, done, total)``, which shows one Rich progress bar per stage."""
    with Progress(
        TextColumn("[bold]{task.description}[/]"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=err,
        transient=True,
    ) as bar:
        tasks: dict[str, TaskID] = {}

        def tick(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        yield tick


def _print_forecasts(metrics: dict[str, dict[str, Any]]) -> None:
    from cabbie.forecast.job import AGAINST, with_median

    table = Table(title="next-slot forecasts, test days (Table II)")
    for col in (
        "model",
        "against",
        "rel. error",
        "median rel.",
        "RMSE (s)",
        "entries",
        "peak median rel.",
        "off-peak median rel.",
    ):
        table.add_column(col, justify="left" if col in ("model", "against") else "right")
    for name, m in metrics.items():
        for against, label in AGAINST.items():
            if against in m:
                a, pk, op = (with_median(m[against][k]) for k in ("all", "peak", "offpeak"))
                table.add_row(
                    name,
                    label,
                    f"{100 * a['rel_error']:.1f}%",
                    f"{100 * a['rel_error_median']:.1f}%",
                    f"{a['rmse']:.1f}",
                    f"{a['n']:,}",
                    f"{100 * pk['rel_error_median']:.1f}%",
                    f"{100 * op['rel_error_median']:.1f}%",
                )
    console.print(table)


_VIN = VINSpec()  # cabbie train's defaults (tests/test_specs.py: one option per field)


@app.command("train")
def train_cmd(
    run: Annotated[Path, typer.Option("--run", help="Run directory (ingested).")],
    model: Annotated[str, typer.Option(help="double or simple.")] = _VIN.kind,
    forecast: Annotated[
        str, typer.Option(help="Forecast for a double model's second reward (RUN/forecast/<name>).")
    ] = str(_VIN.forecast),
    preset: Annotated[
        str, typer.Option(help=f"{', '.join(VIN_PRESETS)} (paper: Table III).")
    ] = _VIN.preset,
    epochs: Annotated[
        int | None, typer.Option(min=0, help="Override the preset's epochs (0: the start).")
    ] = _VIN.epochs,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the checkpoint.")] = False,
    seed: Annotated[
        int, typer.Option(help="Training seed (past 0 the name gets -s<seed>).")
    ] = _VIN.seed,
    split: Annotated[
        str,
        typer.Option(help="days (the run's split.json) or vehicles (taxis split by id)."),
    ] = _VIN.split,
    planner: Annotated[
        str,
        typer.Option(
            help="learned (the paper's VIN), cost (value iteration on learned move costs: "
            "exactly Dijkstra on the current map before training; name gets -cost) or soft "
            "(the same costs trained by the MaxEnt route likelihood; name gets -soft)."
        ),
    ] = _VIN.planner,
    current: Annotated[
        str,
        typer.Option(
            help="The current map it is given: last (the last complete slot's GPS map), or an "
            "information ceiling: own (the departure slot's own GPS map), true (the last "
            "slot's true map) or own-true (the departure slot's true map: what the drivers "
            "see); the true ones need the built-in city; name gets -now-<current>. On roads: "
            "last, or true (the last slot's true edge map, as complete as the closed loop's "
            "measurements; a SUMO run; scored offline as an information ceiling)."
        ),
    ] = _VIN.current,
    score_routes: Annotated[
        bool,
        typer.Option(
            help="Score the planned routes of validation and test trips in metrics.json (a "
            "quick check; `cabbie evaluate` scores them in full)."
        ),
    ] = _VIN.score_routes,
    network: Annotated[str, typer.Option(help=_NETWORK_HELP)] = "grid",
    demos: Annotated[
        str,
        typer.Option(
            help="roads: imitate the drivers, or hindsight (each fit trip's fastest route on "
            "the GPS edge maps of the slots it drove; name gets -td)."
        ),
    ] = "drivers",
    clock: Annotated[
        bool, typer.Option(help="roads: the time of day as a feature (name gets -clock).")
    ] = False,
) -> None:
    """Train a value iteration network to imitate the drivers; write RUN/vin/<name>/; with
    --network roads the double-rewarded graph VIN on the road graph (its --forecast, 'none'
    for none), RUN/roads/models/<forecast>-vin/."""
    from cabbie.vin.train import load_vin_metrics, train

    if _network(network) == "roads":
        fc = None if forecast == "none" else forecast
        _train_roads(run, "vin", fc, epochs, seed, demos, clock, current)
        return

    spec = VINSpec(
        kind=model,
        forecast=forecast,
        planner=planner,
        current=current,
        preset=preset,
        epochs=epochs,
        seed=seed,
        split=split,
        score_routes=score_routes,
    )
    with _bars() as tick:
        train(run, spec, resume=resume, progress=tick)
    table = Table(title="value iteration networks: imitation of the drivers")
    for col in (
        "model",
        "val top-1",
        "val top-2",
        "test top-1",
        "test top-2",
        "test route success",
        "parameters",
    ):
        table.add_column(col, justify="left" if col == "model" else "right")
    for name, m in load_vin_metrics(run).items():
        table.add_row(
            name,
            f"{100 * m['val']['top1']:.1f}%",
            f"{100 * m['val']['top2']:.1f}%",
            f"{100 * m['test']['top1']:.1f}%",
            f"{100 * m['test']['top2']:.1f}%",
            f"{100 * m['test_routes']['success']:.1f}%" if m.get("test_routes") else "-",
            f"{m['parameters']:,}",
        )
    console.print(table)


def _train_roads(
    run: Path,
    kind: str,
    forecast: str | None,
    epochs: int | None,
    seed: int,
    demos: str = "drivers",
    clock: bool = False,
    current: str = "last",
) -> None:
    from cabbie.vin.edgetrain import EdgeSpec, train_edges

    spec = EdgeSpec(
        kind=kind, forecast=forecast, seed=seed, demos=demos, clock=clock, current=current
    )
    if epochs is not None:
        spec = replace(spec, epochs=epochs)
    with _bars() as tick:
        m = train_edges(run, spec, progress=tick)
    table = Table(title=f"{m['name']} on roads: the drivers' next edges")
    for col in ("role", "decisions", "log-likelihood", "top-1"):
        table.add_column(col, justify="left" if col == "role" else "right")
    for role in ("fit", "val", "test"):
        r = m[role]
        table.add_row(role, str(r["steps"]), f"{r['loglik']:.3f}", f"{100 * r['top1']:.1f}%")
    console.print(table)
    console.print(
        f"wrote {run / 'roads' / 'models' / m['name']} (weights.npz, config.json, metrics.json)"
    )


@app.command("loop")
def loop_cmd(
    run: Annotated[Path, typer.Option("--run", help="A run made by `cabbie simulate sumo`.")],
    router: Annotated[
        str, typer.Option(help="cabbie routers to drive: vin, maxent-irl, dijkstra, ... (a,b).")
    ] = "vin,maxent-irl",
    share: Annotated[str, typer.Option(help="Shares (%) of the traffic routed (a,b,...).")] = (
        "1,5,20,50"
    ),
    days: Annotated[str, typer.Option(help="'test' (every test day) or N (the first N).")] = (
        "test"
    ),
    seeds: Annotated[int, typer.Option(help="Seeds (vehicle choice, demand variation).")] = 3,
    window: Annotated[
        str | None,
        typer.Option(help="Departures measured, local hours START-END (grid 8-10, roads 8-11)."),
    ] = None,
    network: Annotated[
        str,
        typer.Option(
            help="What cabbie's routers plan on: grid (cells, their routes made road routes in "
            "their corridor) or roads (RUN/roads, driven as planned, re-planned every 5 min)."
        ),
    ] = "grid",
) -> None:
    """Drive cabbie's routes back into the SUMO city (needs the `sumo` extra): a share of the
    traffic routed by each router, re-planned every slot (roads: every 5 minutes, with SUMO's),
    against SUMO's own routing on current travel times, the equilibrium and free flow;
    RUN/loop/[roads/]results.json and RUN/report/loop[-roads].*."""
    from cabbie.simulate.sumo.tools import require_sumo

    require_sumo()
    from cabbie.simulate.sumo.loop_job import (
        WINDOWS,
        LoopConfig,
        parse_days,
        parse_window,
        run_loop,
    )
    from cabbie.simulate.sumo.loop_report import write_loop_report

    cfg = LoopConfig(
        routers=tuple(r.strip() for r in router.split(",") if r.strip()),
        shares=_floats(share, "--share"),
        seeds=seeds,
        days=parse_days(days),
        network=network,
        **parse_window(window or WINDOWS.get(network, "8-10")),
    )
    with _bars() as tick:
        res = run_loop(run, cfg, progress=tick, say=lambda m: err.print(f"[dim]{m}[/]"))
    page = write_loop_report(run, res)
    table = Table(title="closed loop: travel time saved against SUMO's own routing")
    for col in ("strategy", "share", "trips", "mean (s)", "saved vs SUMO", "95% interval"):
        table.add_column(col, justify="left" if col == "strategy" else "right")
    for row in res["rows"]:
        b = row.get("saved_vs_sumo") or {}
        table.add_row(
            row["strategy"],
            f"{row['share']:g}%",
            f"{row['trips']:,}",
            f"{row['mean_s']:.0f}" if row["mean_s"] is not None else "-",
            f"{b['pct']:+.1f}%" if b.get("pct") is not None else "-",
            f"{b['lo']:+.0f} .. {b['hi']:+.0f} s" if b.get("lo") is not None else "-",
        )
    console.print(table)
    console.print(
        f"{res['simulated']} simulations run ({res['sim_wall_s']:.0f} s); report in {page}"
    )


def _floats(text: str, option: str) -> tuple[float, ...]:
    """Return the comma-separated numbers of ``option``; CabbieError naming a bad one."""
    out = []
    for part in text.split(","):
        try:
            out.append(float(part))
        except ValueError:
            raise CabbieError(f"{option} {text}: {part!r} is not a number") from None
    return tuple(out)


@app.command("roads")
def roads_cmd(
    run: Annotated[Path, typer.Option("--run", help="Run directory (ingested).")],
    net: Annotated[
        Path,
        typer.Option(
            "--net", help="OSM .osm/.pbf file, SUMO .net.xml, or the beijing-roads folder."
        ),
    ],
    fmt: Annotated[
        str | None,
        typer.Option("--format", help="osm, sumo or beijing (default: from the name)."),
    ] = None,
) -> None:
    """Read a road network into RUN/roads (nodes.parquet, edges.parquet): its largest strongly
    connected component, with the source's own ids (needs the `roads` extra)."""
    from cabbie.roads.job import build_roads

    info = build_roads(run, net, fmt)
    console.print(
        f"road network: {info['nodes']:,} nodes, {info['edges']:,} edges, "
        f"{info['length_km']:,.1f} km (largest strongly connected of {info['components']:,} "
        f"components; {info['edges_dropped']:,} edges, {info['length_dropped_km']:.1f} km cut); "
        f"{_share(info['trip_fixes_near_share'])} of the trip fixes lie within it; "
        f"wrote {run / 'roads'}"
    )


@app.command("match")
def match_cmd(
    run: Annotated[Path, typer.Option("--run", help="Run directory with RUN/roads.")],
    gps_error: Annotated[float | None, typer.Option(help="GPS error (sigma), m.")] = None,
    radius: Annotated[float | None, typer.Option(help="Candidate search radius, m.")] = None,
    candidates: Annotated[int | None, typer.Option(help="Candidate edges per fix.")] = None,
    transition: Annotated[
        str | None,
        typer.Option(help="fastest (free-flow time on speed limits) or shortest (distance)."),
    ] = None,
    delta_time: Annotated[
        float | None,
        typer.Option(help="fastest: longest free-flow time between consecutive fixes, s."),
    ] = None,
    delta: Annotated[
        float | None, typer.Option(help="shortest: longest path between consecutive fixes, m.")
    ] = None,
    engine: Annotated[
        str,
        typer.Option(
            help="duckdb (this machine, the default) or spark (Apache Spark, the `spark` extra: "
            "the same matcher per partition of trips, the same artifacts)."
        ),
    ] = "duckdb",
    master: Annotated[
        str | None,
        typer.Option(
            help="--engine spark: the Spark master, local[N] (default local[*]) or "
            "spark://HOST:PORT (RUN on a filesystem every executor sees)."
        ),
    ] = None,
) -> None:
    """Map-match every trip onto RUN/roads (HMM, fastmm): traversals.parquet, match_rejects,
    edge maps etm.npz and edge-level demos.parquet; accuracy against a simulator's truth.
    Options left out take MatchConfig's defaults (docs/architecture.md, "Roads")."""
    _check_engine(engine, master)
    from cabbie.roads.job import run_match
    from cabbie.roads.matching import MatchConfig

    given = {
        "gps_error_m": gps_error,
        "radius_m": radius,
        "candidates": candidates,
        "transition": transition,
        "delta_s": delta_time,
        "delta_m": delta,
    }
    cfg = MatchConfig(**{k: v for k, v in given.items() if v is not None})  # type: ignore[arg-type]
    with _bars() as tick:
        if engine == "spark":
            try:  # the `spark` extra, loaded only here
                from cabbie.ingest.spark import DEFAULT_MASTER
                from cabbie.roads.spark import run_spark_match
            except ImportError as exc:
                raise _spark_extra(exc) from None
            s = run_spark_match(run, cfg, master=master or DEFAULT_MASTER, progress=tick)
        else:
            s = run_match(run, cfg, progress=tick)
    by = s["trips_by_status"]
    rate = f"{s['fixes_per_s']:,.0f} fixes/s" if s.get("fixes_per_s") else "kept from before"
    console.print(
        f"matched {by['matched']:,} of {s['trips']:,} trips ({_share(s['matched_share'])}; "
        f"rejected: {by['too_sparse']:,} too sparse, {by['off_network']:,} off the network, "
        f"{by['broken_path']:,} broken paths), {s['traversals']:,} edge traversals; {rate}; "
        f"edge maps cover {_share(s['etm_coverage'])} of the day-slot-edge entries"
    )
    acc = s.get("accuracy")
    if acc and acc.get("precision") is not None:
        console.print(
            f"against the simulator's routes ({acc['trips']:,} trips): precision "
            f"{_share(acc['precision'])}, recall {_share(acc['recall'])}, exact "
            f"{_share(acc['exact'])} (length-weighted)"
        )
    console.print(f"wrote {run / 'roads'}")


@app.command("roads-geojson")
def roads_geojson_cmd(
    run: Annotated[Path, typer.Option("--run", help="Run directory with RUN/roads.")],
    routes: Annotated[
        int, typer.Option(help="Matched routes to export (the first N trips).")
    ] = 1000,
) -> None:
    """Export RUN/roads/edges.geojson (every edge with its speed limit and mean GPS / true
    speed) and routes.geojson (matched routes) for QGIS or kepler.gl."""
    from cabbie.roads.geojson import export_geojson

    out = export_geojson(run, max_routes=routes)
    console.print(
        f"wrote {out['edges']} ({out['edge_features']:,} edges) and {out['routes']} "
        f"({out['route_features']:,} routes)"
    )


_MAXENT = MaxEntSpec()  # cabbie maxent's defaults (tests/test_specs.py: one option per field)


@app.command("maxent")
def maxent_cmd(
    run: Annotated[Path, typer.Option("--run", help="Run directory (ingested).")],
    epochs: Annotated[
        int | None, typer.Option(help="Epochs (default: MaxEntConfig's).")
    ] = _MAXENT.epochs,
    seed: Annotated[
        int, typer.Option(help="Training seed (past 0 the name gets -s<seed>).")
    ] = _MAXENT.seed,
    split: Annotated[
        str,
        typer.Option(help="days (the run's split.json) or vehicles (taxis split by id)."),
    ] = _MAXENT.split,
    network: Annotated[str, typer.Option(help=_NETWORK_HELP)] = "grid",
    forecast: Annotated[
        str | None,
        typer.Option(help="roads: an edge forecast whose time is a feature (RUN/roads/forecast)."),
    ] = None,
    demos: Annotated[
        str, typer.Option(help="roads: drivers or hindsight (as for `cabbie train`).")
    ] = "drivers",
    clock: Annotated[
        bool, typer.Option(help="roads: the time of day as a feature (name gets -clock).")
    ] = False,
) -> None:
    """Fit the MaxEnt IRL baseline (Ziebart et al. 2008) to the drivers; write RUN/maxent/<name>/
    (routes: Dijkstra on its learned costs; `cabbie evaluate` scores it); with --network roads
    on the road graph's edges, RUN/roads/models/maxent-irl/."""
    from cabbie.maxent.train import train_maxent

    if _network(network) == "roads":
        _train_roads(run, "maxent", forecast, epochs, seed, demos, clock)
        return

    spec = MaxEntSpec(epochs=epochs, seed=seed, split=split)
    with _bars() as tick:
        m = train_maxent(run, spec, progress=tick)
    table = Table(title="MaxEnt IRL: imitation of the drivers (Dijkstra on learned costs)")
    for col in ("split", "epoch kept", "top-1", "top-2", "log-likelihood", "s / epoch"):
        table.add_column(col, justify="left" if col == "split" else "right")
    for role in ("val", "test"):
        r = m[role]
        table.add_row(
            role,
            str(m["epoch"]),
            f"{100 * r['top1']:.1f}%",
            f"{100 * r['top2']:.1f}%",
            f"{r['loglik']:.3f}",
            f"{m['seconds_per_epoch']:.1f}",
        )
    console.print(table)
    console.print(f"wrote {run / 'maxent'} (weights.npz, config.json, log.csv, metrics.json)")


@app.command()
def evaluate(
    run: Annotated[Path, typer.Option("--run", help="Run directory with trained VINs.")],
    max_cases: Annotated[
        int | None, typer.Option(min=1, help="Score at most this many test trips (random).")
    ] = None,
    test_input: Annotated[
        Path | None,
        typer.Option(
            help="Score RUN's models on the trips of these fixes instead (other vehicles): "
            "ingested with RUN's settings into RUN/external/<name>/, report there; RUN's maps "
            "and models are only read."
        ),
    ] = None,
    fmt: Annotated[
        str | None,
        typer.Option("--format", help="Format of --test-input (default: RUN's own)."),
    ] = None,
    name: Annotated[
        str | None,
        typer.Option(help="Name of --test-input under RUN/external/ (default: its file name)."),
    ] = None,
    glob: Annotated[
        bool, typer.Option("--glob", help="--test-input is a pattern (as for ingest).")
    ] = False,
    network: Annotated[str, typer.Option(help=_NETWORK_HELP)] = "grid",
) -> None:
    """Score every router (routing.routers.ROUTERS) on the test trips; write RUN/report/
    (report.md, report.html, results.json); with --network roads RUN/roads/report/. With
    --test-input: other vehicles' trips instead (on roads also matched onto RUN/roads with
    RUN's matching settings), report in RUN/external/<name>/[roads/]report/."""
    from cabbie.evaluation.external import ingest_external
    from cabbie.evaluation.job import evaluate as run_evaluate
    from cabbie.run import Run

    roads = _network(network) == "roads"
    if test_input is None and (fmt or name or glob):
        raise RunError("--format, --name and --glob describe --test-input: give it too")
    if roads:
        from cabbie.evaluation.external import match_external
        from cabbie.evaluation.roads import evaluate_roads

        if test_input is not None and not Run(run).traversals.is_file():
            raise RunError(f"{run}: not matched onto roads; run `cabbie match --run {run}`")
        ext = None
        if test_input is not None:
            ext = ingest_external(Run(run), test_input, name=name, fmt=fmt, glob=glob)
            console.print(f"external input ingested into [bold]{ext.root}[/]")
        with _bars() as tick:
            if ext is not None:
                s = match_external(Run(run), ext, progress=tick)
                console.print(f"matched {s['trips_by_status']['matched']:,} of "
                              f"{s['trips']:,} external trips onto {run}'s roads")  # fmt: skip
            r = evaluate_roads(run, max_cases=max_cases, progress=tick, cases_from=ext)
        _print_road_results(r, ext.root if ext else run)
        return
    ext = None
    if test_input is not None:
        ext = ingest_external(Run(run), test_input, name=name, fmt=fmt, glob=glob)
        console.print(f"external input ingested into [bold]{ext.root}[/]")
    with _bars() as tick:
        results = run_evaluate(run, max_cases=max_cases, progress=tick, cases_from=ext)
    _print_results(results, ext.root if ext else run)


def _print_road_results(r: dict[str, Any], run: Path) -> None:
    table = Table(title=f"routes on roads: {r['cases']} test trips, timed on {r['scored_on']}")
    cols = ("method", "success", "TD regret", "match", "match >= 90%", "edge P", "edge R", "top-1")
    for col in cols:
        table.add_column(col, justify="left" if col == "method" else "right")

    def pct(x: dict[str, Any] | None) -> str:
        ok = x and x.get("n") and x["mean"] == x["mean"]
        return f"{100 * x['mean']:.1f}%" if ok and x else "-"

    for row in r["methods"].values():
        a = row["all"]
        keys = ("success", "regret", "match", "match90", "edge_precision", "edge_recall")
        name = row["label"] + (" (hindsight)" if row["hindsight"] else "")
        table.add_row(name, *(pct(a[k]) for k in keys), pct(row["top1"]))
    console.print(table)
    console.print(f"wrote {run / 'roads' / 'report'} (report.md, results.json, routes.parquet)")


def _network(network: str) -> str:
    if network not in NETWORKS:
        raise CabbieError(f"--network {network!r}: choose one of {', '.join(NETWORKS)}")
    return network


def _print_results(results: dict[str, Any], run: Path) -> None:
    from cabbie.evaluation.kinds import KINDS, by_kind, method_kind, recommended
    from cabbie.evaluation.report import COLUMNS, MAIN_ROWS, pct
    from cabbie.routing.labels import label

    table = Table(title=f"Table IV: ours (paper), {results['cases']:,} test trips")
    keys = ("top1", "top2", "success", "saved")
    for col in ("method", "seeds", *(COLUMNS[k] for k in keys)):
        table.add_column(col, justify="left" if col == "method" else "right")
    for method in MAIN_ROWS:
        m, paper = results["methods"].get(method), results["paper"][method]
        cells = [
            f"{pct(m['all'][k]) if m else 'not run'} "
            f"({'-' if paper[k] is None else f'{paper[k]:.1f}%'})"
            for k in keys
        ]
        table.add_row(label(method), str(m["seeds"]) if m else "0", *cells)
    console.print(table)
    ext = Table(title="every method, all test trips (TD: timed on the slots each route meets)")
    for col in ("method", "kind", *COLUMNS.values()):
        ext.add_column(col, justify="left" if col in ("method", "kind") else "right")
    for method, m in by_kind(results):
        kind = KINDS[method_kind(method, m)]
        ext.add_row(m["label"], kind, *(pct(m["all"][k]) for k in COLUMNS))
    console.print(ext)
    best = recommended(results)
    if best:
        m = results["methods"][best]["all"]
        console.print(
            f"recommended: [bold]{results['methods'][best]['label']}[/] (TD regret "
            f"{pct(m['regret'])}, success {pct(m['success'])}; hindsight methods excluded)"
        )
    console.print(
        f"report: [bold]{run / 'report' / 'report.html'}[/] (and report.md, results.json)"
    )


def _pipeline(out: Path, name: str, **overrides: Any) -> None:
    from cabbie.pipeline import run_pipeline

    cfg = replace(PIPELINES[name], **overrides)
    with _bars() as tick:
        results = run_pipeline(out, cfg, progress=tick, say=lambda m: err.print(f"[dim]{m}[/]"))
    _print_results(results, out)
    console.print(
        f"next: [bold]cabbie serve --run {out}[/] and open http://127.0.0.1:8000/ (the map "
        "page: click an origin and a destination)"
    )


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Run directory.")] = Path("runs/demo"),
    seeds: Annotated[
        int, typer.Option(min=1, help="Training seeds per soft-planner VIN (paper-faithful: 1).")
    ] = _DEMO.seeds,
    city_seed: Annotated[
        int, typer.Option(help="Seed of the built-in city (0: the demo city; see docs/results.md).")
    ] = _DEMO.city_seed,
    regime: Annotated[
        str,
        typer.Option(
            help="The city's traffic: calm, default (the demo city) or volatile "
            "(stronger, faster congestion waves, more incidents, longer trips)."
        ),
    ] = _DEMO.regime,
    full: Annotated[
        bool,
        typer.Option(
            "--full",
            help="Add the ablations: the soft planner with no forecast, the HA and the GP "
            "forecast (about twice the time).",
        ),
    ] = False,
    workers: Annotated[
        int,
        typer.Option(
            min=1,
            help="Forecasts and trainings at a time, each in a one-thread process (1: one "
            "after another in this process, torch's default threads).",
        ),
    ] = _DEMO.workers,
) -> None:
    """The main job on built-in data, small presets: city -> ingest -> forecasts -> the paper's
    VINs and the soft planner's LSTM-VIN -> MaxEnt IRL -> evaluation -> report (stages already
    done in OUT with the same settings are kept)."""
    name = "demo-full" if full else "demo"
    _pipeline(out, name, seeds=seeds, city_seed=city_seed, regime=regime, workers=workers)


@app.command()
def experiment(
    run: Annotated[Path, typer.Option("--run", help="An ingested run (`cabbie ingest`).")],
    preset: Annotated[
        str,
        typer.Option(
            help="real: the forecasters' default presets, 10 VINs x 3 seeds (hours); fast: "
            "their fast presets, 9 VINs x 1 seed (about half an hour)."
        ),
    ] = "real",
    seeds: Annotated[
        int | None, typer.Option(min=1, help="Training seeds per VIN (default: the preset's).")
    ] = None,
    maxent: Annotated[
        bool, typer.Option("--maxent/--no-maxent", help="Fit the MaxEnt IRL baseline too.")
    ] = True,
) -> None:
    """The main job on a run of your own data: every forecaster -> VINs (the paper's and the
    soft planner's, SEEDS each) -> MaxEnt IRL -> evaluation -> report. Resumable: stages done
    with the same settings are kept."""
    if preset not in EXPERIMENTS:
        raise CabbieError(f"--preset {preset!r}: choose one of {', '.join(EXPERIMENTS)}")
    n = PIPELINES[preset].seeds if seeds is None else seeds
    _pipeline(run, preset, seeds=n, learned_seeds=n, maxent=maxent)


@app.command()
def reproduce(
    out: Annotated[Path, typer.Option("--out", help="Run directory.")] = Path("runs/paper"),
    seeds: Annotated[int, typer.Option(min=1, help="Training seeds per VIN.")] = PIPELINES[
        "paper"
    ].seeds,
) -> None:
    """The paper's full settings (Table I forecaster, Table III VIN, 200 epochs): hours."""
    _pipeline(out, "paper", seeds=seeds, learned_seeds=seeds)


@app.command()
def serve(
    run: Annotated[Path, typer.Option("--run", help="Run directory with trained routers.")],
    host: Annotated[str, typer.Option(help="Address to listen on.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=0, max=65535, help="Port (0: any free one).")] = 8000,
    threads: Annotated[int, typer.Option(min=1, help="Torch threads of the process.")] = 1,
    live: Annotated[
        bool,
        typer.Option(
            "--live",
            help="Accept fleet fixes (POST /fixes), keep live maps (GET /live) and their "
            "journal in RUN/live/; route now on them.",
        ),
    ] = False,
    token: Annotated[
        str | None,
        typer.Option(
            help="Bearer token the write endpoints need (default: $CABBIE_TOKEN); --live "
            "beyond loopback refuses to start without one.",
        ),
    ] = None,
    network: Annotated[str, typer.Option(help=_NETWORK_HELP)] = "grid",
    snapshot_every: Annotated[
        int,
        typer.Option(
            min=1,
            help="--live: batches between two snapshots of the live state (RUN/live/"
            "snapshot.npz; a restart applies only the journal after it).",
        ),
    ] = 500,
    workers: Annotated[
        int,
        typer.Option(
            min=0,
            max=64,
            help="--live: answer routes in this many worker processes, fixes in one more "
            "(0: one process does both).",
        ),
    ] = 0,
) -> None:
    """Serve RUN's routers: HTTP API (POST /route, /routes; GET /methods, /maps, /health;
    OpenAPI at /docs) and the map page at /. Models load once, before the server listens.
    With --live also POST /fixes and GET /live (fleet fixes in, live maps out). With
    --network roads: POST /route answers road routes (OSRM /route/v1-like), GET /network
    is the road network as GeoJSON, / its map page; with --live too, live edge maps
    (RUN/live/roads/) and road routes for now on them."""
    if not run.is_dir():
        raise RunError(
            f"--run {run}: no such directory; make a run first (`make demo` writes runs/demo)"
        )
    import ipaddress
    import os
    import socket

    from cabbie.serve.live import TOKEN_ENV

    if workers and not live:
        raise CabbieError("--workers: with --live only (route workers read its live maps)")
    if workers and _network(network) == "roads":
        raise CabbieError("--workers: for the grid only (a road run serves in one process)")

    token = token or os.environ.get(TOKEN_ENV) or None
    if live and token is None:
        try:
            loopback = all(
                ipaddress.ip_address(info[4][0]).is_loopback
                for info in socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
            )
        except (OSError, ValueError):
            loopback = False
        if not loopback:
            raise CabbieError(
                f"--host {host}: --live beyond loopback needs a write token (--token or "
                f"${TOKEN_ENV}); without one listen on 127.0.0.1"
            )
    if _network(network) == "roads":  # with --live: edge maps kept live (cabbie.live.roads)
        from cabbie.serve.roads import LiveRoadService, create_road_app, load_road_service

        def roads(port: int) -> tuple[Any, str]:
            road = load_road_service(run)
            live_road = (
                LiveRoadService(road, token=token, snapshot_every=snapshot_every) if live else None
            )
            n, default = len(road.routers), road.default
            more = "; live" if live else ""
            url = f"http://{host}:{port}/"
            said = f"serving {run}'s roads at {url} ({n} routers, default {default}{more})"
            return create_road_app(road, live_road), said

        _listen_and_serve(host, port, roads, live=live)
        return
    if workers:
        from cabbie.serve.app import listen
        from cabbie.serve.workers import serve_workers

        sock = listen(host, port)
        with sock:
            url = f"http://{host}:{sock.getsockname()[1]}/"
            serve_workers(
                run,
                sock,
                workers=workers,
                token=token,
                snapshot_every=snapshot_every,
                threads=threads,
                say=lambda line: err.print(f"cabbie serve: {line}"),
                announce=lambda pids: err.print(
                    f"serving {run} at {url} (live: {workers} route workers and an ingest "
                    f"process: {pids}); Ctrl-C stops"
                ),
            )
        return

    def grid(port: int) -> tuple[Any, str]:
        from cabbie.serve.app import create_app
        from cabbie.serve.live import LiveService
        from cabbie.serve.service import load_service

        service = load_service(run, threads=threads)
        live_service = (
            LiveService(service, token=token, snapshot_every=snapshot_every) if live else None
        )
        said = (
            f"serving {run} at http://{host}:{port}/ ({len(service.routers)} models, default "
            f"{service.default}{'; live' if live else ''}); Ctrl-C stops"
        )
        return create_app(service, live_service), said

    _listen_and_serve(host, port, grid, live=live)


def _listen_and_serve(
    host: str, port: int, make: Callable[[int], tuple[Any, str]], *, live: bool = False
) -> None:
    """Listen on (host, port) first (a port in use is refused before anything loads), then
    load (``make(port)``: the app and the line to print) and serve with uvicorn."""
    import gc
    import sys

    import uvicorn

    from cabbie.serve.app import listen
    from cabbie.serve.live import SWITCH_INTERVAL_S

    sock = listen(host, port)
    with sock:
        app_, said = make(sock.getsockname()[1])
        err.print(said)
        # The loaded run (models, maps, libraries: ~500k objects) never becomes garbage: out of
        # the collector's sight, a full collection (triggered by a batch's allocations) no
        # longer walks it for 50-600 ms with the GIL held, stalling every request.
        gc.freeze()
        if live:
            # The ingest's worker thread holds the GIL for up to the switch interval each
            # time the event loop lets it go (every socket write): 5 ms by default, a wait
            # a route pays many times over while batches come.
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        uvicorn.Server(uvicorn.Config(app_, log_level="warning")).run(sockets=[sock])


@app.command()
def replay(
    run: Annotated[Path, typer.Option("--run", help="Run whose recorded fixes are sent.")],
    day: Annotated[str, typer.Option(help="The local day to send (YYYY-MM-DD).")],
    url: Annotated[
        str, typer.Option(help="The live service (its base URL or .../fixes).")
    ] = "http://127.0.0.1:8000",
    speed: Annotated[
        float, typer.Option(min=0, help="Seconds of the day per second of wall time (0: flat out).")
    ] = 60.0,
    every: Annotated[float, typer.Option(min=0.01, help="Seconds of wall time per batch.")] = 1.0,
    token: Annotated[
        str | None, typer.Option(help="Bearer token of the service (default: $CABBIE_TOKEN).")
    ] = None,
) -> None:
    """Post RUN's recorded fixes of DAY to a live service (`cabbie serve --live`) in
    accelerated time, as a fleet would: one Arrow batch every --every seconds, each batch id
    made of the day and its number (a retried batch is applied once)."""
    import datetime as dt
    import os

    from cabbie.live.replay import day_fixes, default_url, http_post, recorded_fixes
    from cabbie.live.replay import replay as send
    from cabbie.maps import TrafficMaps
    from cabbie.run import Run

    try:
        when = dt.date.fromisoformat(day)
    except ValueError:
        raise CabbieError(f"--day {day!r}: expected a date such as 2026-03-12") from None
    r = Run(run)
    if not r.ttm.exists():
        raise RunError(f"--run {run}: no ttm.npz; not an ingested run")
    tz = TrafficMaps.load(r.ttm).tz
    fixes, source = recorded_fixes(r)
    fixes = day_fixes(fixes, when, tz)
    target = default_url(url)
    err.print(f"replaying {len(fixes):,} fixes of {when} from {source} to {target} at {speed:g}x")
    post = http_post(target, token or os.environ.get("CABBIE_TOKEN"))
    with Progress(
        TextColumn("[bold]replay[/]"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=err,
        transient=True,
    ) as bar:
        task = bar.add_task("batches", total=None)

        def tick(what: str, done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        out = send(fixes, post, day=when, speed=speed, every_s=every, progress=tick)
    totals = out.last.get("totals", {})
    err.print(
        f"sent {out.fixes:,} fixes in {out.batches:,} batches in {out.wall_s:.1f} s "
        f"({out.retries} retries); service: {totals.get('received', '?')} received, "
        f"{totals.get('kept', '?')} kept, {totals.get('rejected', '?')} rejected, "
        f"{totals.get('pending', '?')} pending"
    )


def main() -> None:
    """Entry point of the console script."""
    app()
