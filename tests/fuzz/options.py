"""Hypothesis strategies: bad (and some good) values of every CLI option, per command.

An option that sets how much work a command does (epochs, days, trips, cases, grid size) gets
small numbers only, so a valid draw stays quick; every option also gets junk, signs, NaN,
infinities and huge numbers where they cost nothing.
"""

from __future__ import annotations

from hypothesis import strategies as st

junk = st.one_of(
    st.text(max_size=12),
    st.sampled_from(["", " ", "-1", "0", "nan", "inf", "-inf", "1e400", "1.5", "0x10", "../x"]),
    st.sampled_from(["3x3", "0x0", "-2x4", "4x", "x", "07:99-19:00", "20-8", "8-8", "1min", "0s"]),
)
number = st.one_of(
    st.integers(-(10**12), 10**12).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(str),
)
small = st.integers(-3, 2).map(str)
grid = st.builds(lambda r, c: f"{r}x{c}", st.integers(-2, 12), st.integers(-2, 12))

#: Per command: its fixed arguments (RUN and INPUT stand for paths), and each option's values.
OPTIONS: dict[str, tuple[list[str], dict[str, st.SearchStrategy[str]]]] = {
    "ingest": (
        ["ingest", "INPUT", "--format", "tdrive", "--out", "OUT", "--grid", "4x4"],
        {
            "--format": junk | st.sampled_from(["tdrive", "csv", "porto", "parquet"]),
            "--grid": junk | grid,
            "--bbox": junk | number | st.sampled_from(["data", "sf", "1,2,3", "1,1,0,0"]),
            "--slot": junk | number | st.sampled_from(["20min", "60min", "7min", "25h"]),
            "--hours": junk | st.sampled_from(["8-20", "0-24", "7:30-19", "25-26"]),
            "--tz": junk | st.sampled_from(["UTC", "Asia/Shanghai", "Mars/Olympus"]),
            "--columns": junk | st.sampled_from(["vehicle=a", "time=", "foo=bar", "a=b=c"]),
            "--max-speed": junk | number,
            "--gap": junk | number,
            "--stay": junk | number,
            "--min-cells": junk | number,
            "--ttm-stat": junk | st.sampled_from(["mean", "median", "trimmed"]),
        },
    ),
    "simulate": (
        ["simulate", "city", "--out", "OUT", "--days", "2", "--trips-per-day", "5"],
        {
            "--days": junk | small,
            "--trips-per-day": junk | small,
            "--grid": junk
            | st.builds(lambda r, c: f"{r}x{c}", st.integers(-2, 7), st.integers(-2, 7)),
            "--seed": junk | number,
            "--naive-share": junk | number,
        },
    ),
    "sample": (
        ["simulate", "sample", "--out", "OUT/s.parquet", "--fixes", "50"],
        {"--fixes": junk | small, "--seed": junk | number},
    ),
    "forecast": (
        ["forecast", "--run", "RUN", "--model", "ha"],
        {
            "--model": junk | st.sampled_from(["ha", "last", "yesterday", "nope", "../../x"]),
            "--preset": junk | st.sampled_from(["fast", "paper", "nope"]),
            "--m": junk | number,
            "--folds": junk | small,
            "--epochs": junk | small,
        },
    ),
    "train": (
        ["train", "--run", "RUN", "--model", "simple", "--preset", "fast", "--epochs", "0"],
        {
            "--model": junk | st.sampled_from(["simple", "double", "triple"]),
            "--forecast": junk | st.sampled_from(["ha", "lstm", "../../../escaped"]),
            "--preset": junk | st.sampled_from(["fast", "nope"]),
            "--epochs": junk | st.sampled_from(["-2", "-1", "0", "x"]),
            "--seed": junk | number,
            "--split": junk | st.sampled_from(["days", "vehicles", "hours"]),
            "--planner": junk | st.sampled_from(["learned", "cost", "oracle"]),
        },
    ),
    "maxent": (
        ["maxent", "--run", "RUN", "--epochs", "1"],
        {
            "--epochs": junk | small,
            "--seed": junk | number,
            "--split": junk | st.sampled_from(["days", "vehicles", "hours"]),
        },
    ),
    "evaluate": (
        ["evaluate", "--run", "RUN"],
        {"--max-cases": junk | number},
    ),
    # RUN is a built-in city, not a SUMO one: every option is checked before the run is read.
    "loop": (
        ["loop", "--run", "RUN"],
        {
            "--router": junk | st.sampled_from(["vin", "dijkstra,maxent-irl", ",", "td-oracle"]),
            "--share": junk | number | st.sampled_from(["1,5", "0", "100", "1,,2", "50,150"]),
            "--days": junk | number | st.sampled_from(["test", "²", "٣", "1²", "0", "99999999"]),
            "--seeds": junk | small,
            "--window": junk | st.sampled_from(["8-10", "10-8", "8-", "-", "8-8", "nan-inf"]),
        },
    ),
    # Reaching the simulation means every option was accepted (it is tested elsewhere).
    "sumo": (
        ["simulate", "sumo", "--out", "OUT", "--days", "1"],
        {
            "--days": junk | small,
            "--seed": junk | number,
            "--net": junk | st.sampled_from(["spider", "RUN/ttm.npz", "x.net.xml", "../x.osm"]),
            "--background": junk | number,
            "--fares": junk | number,
            "--grid": junk | grid | st.sampled_from(["100000x100000", "300x300", "2x2"]),
        },
    ),
}


@st.composite
def command_line(draw: st.DrawFn, command: str) -> tuple[list[str], str, str]:
    """Return (arguments, option, value): ``command``'s fixed arguments with one option set."""
    fixed, options = OPTIONS[command]
    option = draw(st.sampled_from(sorted(options)))
    value = draw(options[option])
    args = list(fixed)
    if option in args:  # replace a fixed value rather than giving the option twice
        i = args.index(option)
        del args[i : i + 2]
    return [*args, option, value], option, value
