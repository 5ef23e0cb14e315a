"""The route service's request and response models (Pydantic): what ``/docs`` shows.

Requests are validated here (types, ranges, unknown fields, the batch limit); what only the run
can say (a point outside its bbox, a time outside its days and hours, an unknown method) is the
service's check (``serve.service``). Either way a bad request gets a 4xx whose ``message``
names the field.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

#: The most origin-destination pairs one ``POST /routes`` may hold.
MAX_BATCH = 10_000
#: The most methods one ``POST /route`` may compare with.
MAX_COMPARE = 16
#: The longest method or model name a request may hold (the run's are far shorter).
MAX_NAME = 100

Kind = Literal["current", "predicted"]


class _Strict(BaseModel):
    """A request part: unknown fields are refused (a typo such as ``lng`` is named, not dropped)."""

    model_config = ConfigDict(extra="forbid")


class Point(_Strict):
    """A position in WGS 84 degrees."""

    lon: float = Field(ge=-180, le=180, allow_inf_nan=False, examples=[116.40])
    lat: float = Field(ge=-90, le=90, allow_inf_nan=False, examples=[39.91])


class RouteRequest(_Strict):
    """``POST /route``: one trip, planned by ``method`` and by each of ``compare``."""

    origin: Point
    destination: Point
    depart: datetime | None = Field(
        default=None,
        description="ISO-8601 departure; a time without a zone is read in the run's time zone; "
        "omitted: now (the fleet's clock under --live, else the wall clock); any date: a day "
        "that is not one of the run's is routed on history for its weekday and slot, and on "
        "the live maps where the fleet reports",
        examples=["2026-03-12T09:00:00+08:00"],
    )
    method: str | None = Field(
        default=None,
        max_length=MAX_NAME,
        description="a method (GET /methods) or one trained model's name; default: the best "
        "method of the run's report",
    )
    compare: list[Annotated[str, Field(max_length=MAX_NAME)]] = Field(
        default_factory=list, max_length=MAX_COMPARE
    )


class Pair(_Strict):
    """One trip of a batch; ``depart`` defaults to the batch's."""

    origin: Point
    destination: Point
    depart: datetime | None = None


class RoutesRequest(_Strict):
    """``POST /routes``: up to ``MAX_BATCH`` trips, planned together by one method."""

    pairs: list[Pair] = Field(min_length=1, max_length=MAX_BATCH)
    depart: datetime | None = Field(
        default=None,
        description="for pairs without their own; omitted (and no pair has its own): now; "
        "any date, as POST /route",
    )
    method: str | None = Field(default=None, max_length=MAX_NAME)
    geometry: bool = Field(default=False, description="add each route's [lon, lat] positions")


class Move(BaseModel):
    """One move of a route: the cell it leaves, its direction, the slot it starts in and its
    predicted traverse time (null where the predicted map has none)."""

    cell: tuple[int, int]
    direction: str
    slot: int
    seconds: float | None


class RouteProperties(BaseModel):
    """A route's properties in the GeoJSON answer of ``POST /route``."""

    method: str
    label: str
    model: str
    role: Literal["route", "compare"]
    hindsight: bool
    reached: bool
    eta_s: float | None
    distance_m: float | None = None  # through the cells' centres
    depart: str
    arrive: str | None
    moves: list[Move]


class RouteFeature(BaseModel):
    """A route as a GeoJSON LineString through its cells' centres."""

    type: Literal["Feature"] = "Feature"
    geometry: dict[str, Any]
    properties: RouteProperties


class RouteAnswer(BaseModel):
    """``POST /route``: a GeoJSON FeatureCollection, the asked method's route first."""

    type: Literal["FeatureCollection"] = "FeatureCollection"
    features: list[RouteFeature]
    depart: str
    day: str
    slot: int
    eta_maps: str
    models: dict[str, str]
    origin: dict[str, Any]
    destination: dict[str, Any]


class BatchRoute(BaseModel):
    """One route of a batch: its cells (``row * cols + col``), whether it reached the
    destination, its ETA on the predicted maps."""

    cells: list[int]
    reached: bool
    eta_s: float | None
    distance_m: float | None = None  # through the cells' centres
    coordinates: list[tuple[float, float]] | None = None


class RoutesAnswer(BaseModel):
    """``POST /routes``: one route per pair, in order."""

    method: str
    model: str
    eta_maps: str
    cols: int
    count: int
    routes: list[BatchRoute]


class MethodInfo(BaseModel):
    """A method the service plans with: its trained models and its line in the run's report."""

    method: str
    label: str
    models: list[str]
    hindsight: bool
    default: bool
    success: float | None
    regret: float | None


class Methods(BaseModel):
    """``GET /methods``."""

    default: str
    reason: str
    methods: list[MethodInfo]


class ErrorAnswer(BaseModel):
    """Every error, whatever its status (404 and 405 too): ``message`` names the field,
    ``code`` says what went wrong for a program (``invalid_field``, ``malformed_json``,
    ``not_found``, ``method_not_allowed``, ``too_large``, ``unauthorized``, ``busy``, ...),
    ``detail`` lists each problem with its place."""

    message: str
    code: str
    detail: list[dict[str, Any]]
