"""The report's names of routing methods (the paper's where it has one)."""

from __future__ import annotations

LABELS = {
    "lstm-vin": "LSTM-VIN",
    "simple-vin": "Simple-VIN",
    "dijkstra": "Dijkstra",
    "gp-vin": "GS-VIN",
    "ha-vin": "HA-VIN",
    "convlstm-vin": "ConvLSTM-VIN",
    "dijkstra-predicted": "Dijkstra (LSTM forecast)",
    "dijkstra-fade": "Dijkstra (live fading into HA, time-dependent)",
    "td-oracle": "TD oracle",
    "dijkstra-true-map": "Dijkstra (true departure map)",
    "dijkstra-true-last": "Dijkstra (true last-slot map)",
    "driver": "Driver (recorded)",
    "driver-true": "Driver (true path)",
    "maxent-irl": "MaxEnt IRL",
    "last-vin": "Last-map VIN",
    "yesterday-vin": "Yesterday VIN",
    "dcrnn-vin": "DCRNN-VIN",
    "vin": "Current-map VIN",  # a road VIN trained with no forecast (``--forecast none``)
}
#: Forecasters' names in the report (``dijkstra-<forecast>``: Dijkstra on that edge forecast).
FORECAST_LABELS = {"ha": "HA", "gp": "GP", "lstm": "LSTM", "dcrnn": "DCRNN", "last": "last-slot",
                   "yesterday": "yesterday's"}  # fmt: skip
#: The planners on learned costs, by the suffix of their VINs' names (``specs.VINSpec.method``).
#: ``td``: a road planner trained on the fastest routes of past trips (``--demos hindsight``).
PLANNER_LABELS = {"cost": "cost planner", "soft": "soft planner", "td": "trained on fastest routes"}
#: The information ceilings' current maps (``vin.model.CURRENT_MAPS``), by their name suffix.
CURRENT_LABELS = {
    "own": "departure slot's own GPS map",
    "true": "true last-slot map",
    "own-true": "departure slot's true map",
}


def label(method: str) -> str:
    """Return the report's name of a method (the paper's where it has one); a VIN on a
    planner of learned costs gets the planner's name, e.g. "LSTM-VIN (soft planner)"."""
    head, _, fc = method.partition("-")
    if head == "dijkstra" and fc in FORECAST_LABELS:
        return f"Dijkstra ({FORECAST_LABELS[fc]} forecast)"
    base, now, current = method.partition("-now-")
    notes = [f"{CURRENT_LABELS.get(current, current)} as current map"] if now else []
    vin, _, planner = base.rpartition("-")
    if planner in PLANNER_LABELS and vin in LABELS:
        base, notes = vin, [PLANNER_LABELS[planner], *notes]
    if base not in LABELS:
        return method
    return LABELS[base] + (f" ({', '.join(notes)})" if notes else "")
