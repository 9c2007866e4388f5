"""Request and response bodies of the labelling API (what FastAPI validates and documents)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Path
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    WithJsonSchema,
)


def _whole_score(v: object) -> int:
    """A JSON number that is a whole 1..10 (7, or 7.0: JSON has one number type); 5.5, NaN, booleans and
    strings ("7") are refused."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"score must be a number from 1 to 10, got {type(v).__name__}")
    if isinstance(v, float) and not v.is_integer():
        raise ValueError(f"score must be a whole number from 1 to 10, got {v}")
    if not 1 <= v <= 10:
        raise ValueError(f"score must be from 1 to 10, got {v:g}")
    return int(v)


Score = Annotated[
    int,
    BeforeValidator(_whole_score),
    WithJsonSchema(
        {
            "type": "integer",
            "minimum": 1,
            "maximum": 10,
            "description": "an integer from 1 (worst) to 10 (best)",
        }
    ),
]
# Window ids are SQLite rowids (64-bit): anything larger is a 422, never an overflow inside the database.
WindowId = Annotated[int, Path(ge=0, le=2**63 - 1, description="a window id from POST /api/next")]

# Whitespace as JSON Schema patterns (ECMA-262) define it, spelled out so every regex engine agrees on it.
_SPACE = (
    "\t\n\v\f\r \u00a0\u1680\u2000\u2001\u2002\u2003\u2004\u2005\u2006\u2007\u2008\u2009\u200a"
    "\u2028\u2029\u202f\u205f\u3000\ufeff"
)


def _name(v: str) -> str:
    """The name without surrounding whitespace; a blank one is refused."""
    name = v.strip(_SPACE)
    if not name:
        raise ValueError("the labeller name is blank; give a name, e.g. 'ada'")
    return name


# The limits apply to the name as sent, as the schema states: at most 100 characters, at least one of them not
# whitespace (the schema's pattern; ``_name`` checks it with a readable message). Surrounding whitespace is then
# dropped.
LabellerName = Annotated[
    str,
    StringConstraints(min_length=1, max_length=100),
    AfterValidator(_name),
    Field(
        description="who is scoring: a name given once on the page",
        examples=["ada"],
        json_schema_extra={"pattern": f"[^{_SPACE}]"},
    ),
]


class Body(BaseModel):
    """Request bodies refuse unknown fields, so a typo is a 422, not a silently ignored value."""

    model_config = ConfigDict(extra="forbid")


class NextIn(Body):
    """Ask for the next window to score."""

    labeller: LabellerName


class LabelIn(Body):
    """A score for one window."""

    score: Score
    labeller: LabellerName
    seconds: (
        Annotated[
            float,
            Field(
                ge=0, le=86_400, strict=True, allow_inf_nan=False, description="seconds spent on this window"
            ),
        ]
        | None
    ) = None


class SkipIn(Body):
    """ "Can't tell": set the window aside."""

    labeller: LabellerName


class WindowOut(BaseModel):
    """A window leased to the labeller who asked. Never carries the window's true return."""

    id: int
    run_id: int
    run: str = Field(description="the name of the run the window comes from")
    length: int = Field(
        description="real steps in the window: the GIF has one frame per step after the context"
    )
    gif_url: str
    lease_expires: float | None = Field(description="unix time when the window returns to the pool")
    legend: str = Field(description="what the GIF shows")
    task: str | None = Field(None, description="what good behaviour is in this run, as the trainer stated it")
    rubric: str | None = Field(
        None, description="how to score a window of this run, as the trainer stated it"
    )
    examples: int = Field(
        0, description="example windows of this run with their scores (GET /api/runs/{run_id})"
    )
    episode_step: int | None = Field(
        None, description="the window's first step within its episode (0: first)"
    )
    episode_end: bool | None = Field(None, description="the window's last step ended its episode")
    context_frames: int = Field(
        0, description="leading GIF frames (faded) that show the steps before the window"
    )


class ExampleOut(BaseModel):
    """An example window shown before the first real one, with the score it deserves."""

    index: int
    score: float = Field(description="the score the window deserves under the run's rubric, 1..10")
    why: str
    gif_url: str


class RunOut(BaseModel):
    """What the page tells a labeller about a run before they score its windows."""

    id: int
    name: str
    task: str | None = Field(description="what good behaviour is in this run")
    rubric: str | None = Field(description="how to score a window: what deserves a high, low or middle score")
    finished: bool = Field(description="the run has finished training: its windows are offered no more")
    examples: list[ExampleOut]


class Unshown(BaseModel):
    """A window the page cannot show: it went back to the pool, and is not offered again by this server."""

    id: int
    detail: str = Field(description="why, and how to fix it")


class NextOut(BaseModel):
    """The next window, or None when nothing is waiting (ask again after ``retry_after_s``)."""

    window: WindowOut | None
    retry_after_s: float
    unshown: list[Unshown] = Field(
        default_factory=list, description="windows passed over on the way because they cannot be shown"
    )


class LabelOut(BaseModel):
    """A stored score: it is on disk before this response is sent."""

    label_id: int
    window_id: int
    score: int
    labeller: str
    repeated: bool = False  # a retry of a label already stored (same labeller, same score): nothing changed


class SkipOut(BaseModel):
    """A window set aside."""

    window_id: int
    status: str


class Metric(BaseModel):
    """One of the trainer's latest figures."""

    key: str
    label: str
    value: float


class StatsOut(BaseModel):
    """Progress of the labelling and the reward model's latest figures (no ground truth)."""

    run: str | None
    run_id: int | None = Field(
        None, description="the run whose labellers the page shows: the one served, else the newest"
    )
    labelled: int
    pending: int
    leased: int
    skipped: int
    label_budget: int | None
    labels_per_minute: float = Field(description="over the last five minutes")
    labels_used: int | None = Field(None, description="labels the reward model was last fit on")
    finished: bool = Field(False, description="every run shown has finished training: no window is offered")
    waiting_for_labels: bool = Field(False, description="the trainer holds training until labels come back")
    trainer_seen_s: float | None = Field(None, description="seconds since the trainer last reported")
    progress: float | None = Field(None, description="share of its training steps the trainer has done")
    seconds_left: float | None = Field(None, description="the trainer's estimate of its training time left")
    labels_still_useful: int | None = Field(
        None,
        description="labels the live run can still use: its budget less the labels given (0 once finished)",
    )
    metrics: list[Metric]


class ErrorOut(BaseModel):
    """What went wrong and how to fix it."""

    detail: str


class FieldError(BaseModel):
    """One invalid field."""

    loc: list[str | int]
    msg: str
    type: str


class ValidationErrorOut(BaseModel):
    """A malformed request: ``detail`` is one readable line, ``errors`` lists each field."""

    detail: str
    errors: list[FieldError]


class AgreementOut(BaseModel):
    """How closely the scores of one window, scored more than once, agree (``rp_callback.repeats``)."""

    pairs: int = Field(default=0, description="pairs of labels of one window")
    mean_abs_diff: float | None = Field(
        default=None, description="mean absolute difference of a pair's scores, score points (None: no pair)"
    )
    correlation: float | None = Field(
        default=None,
        description="Pearson's r of the pairs (None below 3 pairs, or where the scores do not vary)",
    )


class LabellerOut(BaseModel):
    """One labeller's figures in a run: from the queue (labels, seconds) and from the trainer's last fit."""

    name: str = Field(description="as the labeller typed it: user input, shown as text only")
    labels: int = Field(description="labels given in this run")
    labels_used: int | None = Field(description="of them, labels the last fit used (None: no fit yet)")
    median_seconds: float | None = Field(description="median seconds per label (None: no times sent)")
    distinct_scores: int = Field(description="how many different scores they gave")
    mean_score: float | None
    rms: float | None = Field(
        description="RMS of their score minus the model's predicted score on their windows, score points"
    )
    bias: float | None = Field(
        description="mean of their score minus the model's: > 0 they score higher than the model, score points"
    )
    rms_calibrated: float | None = Field(
        None, description="calibration on: the RMS left after their own map of the model's prediction"
    )
    scale: float | None = Field(None, description="calibration on: their map's slope (1: the pooled scale)")
    offset: float | None = Field(None, description="calibration on: their map's offset, score points")
    test_retest: AgreementOut = Field(
        default_factory=lambda: AgreementOut(),
        description="their own scores of a window they scored more than once",
    )
    with_others: AgreementOut = Field(
        default_factory=lambda: AgreementOut(),
        description="their score of a window against another labeller's of the same window (r: theirs against "
        "the other's)",
    )
    flags: list[str] = Field(description="plain-words warnings about their scores; empty when none")


class LabellersOut(BaseModel):
    """Every labeller of a run, with how far the reward model sits from their scores."""

    run_id: int
    run: str
    fit_step: int | None = Field(description="the trainer's step at the last fit (None: no fit yet)")
    calibrated: bool = Field(description="the last fit calibrated each labeller's use of the scale")
    labels: int = Field(default=0, description="labels given in this run")
    repeats: int = Field(
        default=0,
        description="of them, labels of a window labelled before (repeats, which count against the budget)",
    )
    test_retest: AgreementOut = Field(
        default_factory=lambda: AgreementOut(),
        description="pairs of labels of one window by the same labeller",
    )
    inter_labeller: AgreementOut = Field(
        default_factory=lambda: AgreementOut(),
        description="pairs of labels of one window by two different labellers",
    )
    labellers: list[LabellerOut]


class PotentialOut(BaseModel):
    """The last fit's learned potential over a grid env's map: one value per cell, None where none was seen."""

    rows: int
    cols: int
    phi: list[list[float | None]] = Field(
        description="(rows, cols) mean Phi of each visited cell, label units"
    )


class DiagnosticsOut(BaseModel):
    """What the page's diagnostic plots draw; per-labeller lists are in the order of ``labellers``."""

    run_id: int
    labellers: list[str]
    label_times: list[list[float]] = Field(description="seconds since the run's first label, per label")
    histograms: list[list[int]] = Field(description="labels per score 1..10 (rounded), per labeller")
    fit_step: int | None = Field(description="the trainer's step at the last fit (None: no fit yet)")
    given: list[float] = Field(description="last fit: each fitted window's score as given")
    predicted: list[float] = Field(description="last fit: the model's predicted score of the same window")
    labeller: list[int] = Field(description="last fit: who scored the window, an index into labellers")
    potential: PotentialOut | None = Field(
        None,
        description="last fit, grid envs with a potential-form model: the learned potential over the map",
    )
