"""The JSON API: next window for a labeller, a window's GIF, submit a score, skip, stats, labeller QC. Routes
stay thin."""

from __future__ import annotations

from dataclasses import asdict, replace
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request, Response
from fastapi import Path as FastPath
from starlette.concurrency import run_in_threadpool

from labeller.render import NoRendererError
from rp_callback.queue import AlreadyLabelledError, InvalidScoreError, UnknownRunError, UnknownWindowError
from webui.deps import QueueDep, RunDep, Served, ServedDep, SettingsDep, require_token
from webui.intro import Intros, RunIntro
from webui.labellers import run_diagnostics, run_labellers
from webui.schemas import (
    DiagnosticsOut,
    ErrorOut,
    ExampleOut,
    LabelIn,
    LabellersOut,
    LabelOut,
    NextIn,
    NextOut,
    RunOut,
    SkipIn,
    SkipOut,
    StatsOut,
    Unshown,
    ValidationErrorOut,
    WindowId,
    WindowOut,
)
from webui.settings import Settings
from webui.stats import page_stats

router = APIRouter(prefix="/api", tags=["labelling"])
MALFORMED: dict[int | str, dict[str, Any]] = {
    400: {"model": ErrorOut, "description": "the body could not be parsed (not JSON, not UTF-8)"},
    422: {"model": ValidationErrorOut},
}
NOT_FOUND: dict[int | str, dict[str, Any]] = {404: {"model": ErrorOut, "description": "no such window"}}
TOKEN: dict[int | str, dict[str, Any]] = {401: {"model": ErrorOut, "description": "labeller token missing"}}
GIF_CACHE = "private, max-age=86400"  # a window's GIF never changes once built
MAX_PASSED_OVER = 20  # windows that cannot be shown, passed over in one request (the rest: at the next)


async def get_intros(request: Request) -> Intros:
    """The app's run introductions (task, rubric, example windows)."""
    return request.app.state.intros


IntrosDep = Annotated[Intros, Depends(get_intros)]


def _as_stated(intro: RunIntro, settings: Settings) -> RunIntro:
    """The run's introduction as the page shows it: the server's ``task`` and ``rubric`` (``--task``,
    ``--rubric``) in place of the run's own where they are set ("": none); what the run stored stays as it is.
    """
    return replace(
        intro,
        task=intro.task if settings.task is None else settings.task,
        rubric=intro.rubric if settings.rubric is None else settings.rubric,
    )


def _unknown(window_id: int) -> HTTPException:
    return HTTPException(404, f"no window with id {window_id}; ask POST /api/next for a window to score")


def _labelled(window_id: int) -> HTTPException:
    return HTTPException(
        409, f"window {window_id} already has a score; ask POST /api/next for another window"
    )


@router.post(
    "/next",
    dependencies=[Depends(require_token)],
    response_model=NextOut,
    responses={**MALFORMED, **TOKEN},
    summary="Next window",
)
async def next_window(body: NextIn, served: ServedDep, run_id: RunDep) -> Response:
    """Leases the most uncertain waiting window to the labeller (or returns the one they already hold).

    Its GIF is made first (usually it was, ahead of demand: each lease wakes the prefetcher): a window that
    cannot be shown goes back to the pool (nothing stored changes), is listed in ``unshown`` with the reason,
    and the next one is offered instead.
    """
    out = await served.call(_lease, body.labeller, served, run_id)
    # encoded here: returned as a model, FastAPI would validate it a second time first (``response_model``
    # above still documents it)
    return Response(out.model_dump_json(), media_type="application/json")


def _lease(labeller: str, served: Served, run_id: int | None) -> NextOut:
    queue, gifs, settings, writes = served.queue, served.gifs, served.settings, served.writes
    unshown: list[Unshown] = []
    for _ in range(MAX_PASSED_OVER):
        with writes:
            window_id = queue.next_window(
                labeller, settings.lease_seconds, run_id=run_id, exclude=list(gifs.failed)
            )
        if window_id is None:
            break
        served.prefetcher.wake()  # the line moved up by one
        try:
            view = gifs.view(window_id)
        except NoRendererError as e:
            with writes:
                queue.release(window_id, labeller)
            unshown.append(Unshown(id=window_id, detail=str(e)))
            continue
        intro = _as_stated(served.intros.run(view.run_id), settings)
        window = WindowOut(
            **asdict(replace(view, task=intro.task or None)),
            gif_url=f"/api/windows/{window_id}/gif",
            rubric=intro.rubric or None,
            examples=len(intro.examples),
        )
        return NextOut(window=window, retry_after_s=settings.poll_seconds, unshown=unshown)
    return NextOut(window=None, retry_after_s=settings.poll_seconds, unshown=unshown)


@router.get(
    "/windows/{window_id}/gif",
    response_class=Response,
    responses={200: {"content": {"image/gif": {}}, "description": "a looping GIF"}, **NOT_FOUND, **MALFORMED},
    summary="A window's GIF",
)
async def window_gif(window_id: WindowId, served: ServedDep) -> Response:
    """The window replayed from its render states: one frame per step, looping; built once, then cached."""
    gifs = served.gifs
    try:
        data = gifs.in_memory(window_id) or await served.call(gifs.gif, window_id)
    except UnknownWindowError as e:
        raise _unknown(window_id) from e
    except NoRendererError as e:
        raise HTTPException(404, str(e)) from e
    return Response(content=data, media_type="image/gif", headers={"Cache-Control": GIF_CACHE})


@router.post(
    "/windows/{window_id}/label",
    status_code=201,
    dependencies=[Depends(require_token)],
    responses={
        **NOT_FOUND,
        200: {"model": LabelOut, "description": "a retry of a label already stored; nothing changed"},
        409: {"model": ErrorOut, "description": "already labelled (by someone else, or another score)"},
        **MALFORMED,
        **TOKEN,
    },
    summary="Score a window",
)
async def label_window(window_id: WindowId, body: LabelIn, served: ServedDep, response: Response) -> LabelOut:
    """Stores an integer score 1..10 for the window, with the labeller and the seconds they took.

    Safe to retry: when a response was lost (the server died after storing the label), sending the same
    score again from the same labeller answers 200 with ``repeated: true`` and stores nothing new.
    """
    return await served.call(_label, window_id, body, served, response)


def _label(window_id: int, body: LabelIn, served: Served, response: Response) -> LabelOut:
    queue = served.queue
    try:
        with served.writes:
            label_id = queue.label(window_id, body.score, body.labeller, body.seconds)
    except UnknownWindowError as e:
        raise _unknown(window_id) from e
    except AlreadyLabelledError as e:
        stored = queue.label_of(window_id)
        if stored is not None and stored.labeller == body.labeller and stored.score == body.score:
            response.status_code = 200
            assert stored.id is not None
            return LabelOut(
                label_id=stored.id,
                window_id=window_id,
                score=body.score,
                labeller=body.labeller,
                repeated=True,
            )
        raise _labelled(window_id) from e
    except InvalidScoreError as e:
        raise HTTPException(422, str(e)) from e
    return LabelOut(label_id=label_id, window_id=window_id, score=body.score, labeller=body.labeller)


@router.post(
    "/windows/{window_id}/skip",
    dependencies=[Depends(require_token)],
    responses={
        **NOT_FOUND,
        409: {"model": ErrorOut, "description": "already labelled"},
        **MALFORMED,
        **TOKEN,
    },
    summary="Skip a window",
)
async def skip_window(window_id: WindowId, body: SkipIn, served: ServedDep) -> SkipOut:
    """ "Can't tell": sets the window aside; it is not shown again."""
    try:
        await served.call(_skip, window_id, body.labeller, served)
    except UnknownWindowError as e:
        raise _unknown(window_id) from e
    except AlreadyLabelledError as e:
        raise _labelled(window_id) from e
    return SkipOut(window_id=window_id, status="skipped")


def _skip(window_id: int, labeller: str, served: Served) -> None:
    with served.writes:
        served.queue.skip(window_id, labeller)


@router.get("/stats", summary="Progress and RP figures")
def stats(queue: QueueDep, settings: SettingsDep, run_id: RunDep) -> StatsOut:
    """Labelled, pending and budget, labels per minute, and the trainer's latest RP figures (no ground truth)."""
    return page_stats(queue, run_id, settings.run)


def _served_run(run_id: int, served: int | None, intros: Intros) -> Any:
    """The run's introduction, or 404 when the app does not serve it (``--run`` names another)."""
    try:
        if served is not None and run_id != served:
            raise UnknownRunError(run_id)
        return intros.run(run_id)
    except UnknownRunError as e:
        raise HTTPException(
            404, f"no run with id {run_id} is served here; a window's run_id names its run"
        ) from e


RunId = Annotated[int, FastPath(ge=0, le=2**63 - 1, description="a run id, as a window's run_id gives it")]


@router.get(
    "/runs/{run_id}", responses={**NOT_FOUND, **MALFORMED}, summary="A run's task, rubric and examples"
)
def run_intro(
    run_id: RunId, queue: QueueDep, intros: IntrosDep, served: RunDep, settings: SettingsDep
) -> RunOut:
    """What a labeller is told before scoring the run's windows: what good behaviour is, how to score a
    window, and example windows with the score each deserves."""
    intro = _as_stated(_served_run(run_id, served, intros), settings)
    row = next((r for r in queue.runs() if r.id == run_id), None)
    return RunOut(
        id=run_id,
        name=intro.name,
        task=intro.task or None,
        rubric=intro.rubric or None,
        finished=row is not None and row.finished_at is not None,
        examples=[
            ExampleOut(index=i, score=e.score, why=e.why, gif_url=f"/api/runs/{run_id}/examples/{i}/gif")
            for i, e in enumerate(intro.examples)
        ],
    )


@router.get(
    "/runs/{run_id}/examples/{index}/gif",
    response_class=Response,
    responses={200: {"content": {"image/gif": {}}, "description": "a looping GIF"}, **NOT_FOUND, **MALFORMED},
    summary="An example window's GIF",
)
async def example_gif(
    run_id: RunId, index: Annotated[int, FastPath(ge=0, le=1000)], intros: IntrosDep, served: RunDep
) -> Response:
    """An example window of the run, drawn as the run's own windows are."""
    await run_in_threadpool(_served_run, run_id, served, intros)
    try:
        data = await run_in_threadpool(intros.example_gif, run_id, index)
    except (IndexError, NoRendererError) as e:
        raise HTTPException(404, str(e)) from e
    return Response(content=data, media_type="image/gif", headers={"Cache-Control": GIF_CACHE})


# Labellers' names and how far each sits from the model: behind the labeller token, where one is set.
@router.get(
    "/runs/{run_id}/labellers",
    dependencies=[Depends(require_token)],
    responses={**NOT_FOUND, **MALFORMED, **TOKEN},
    summary="Each labeller's figures",
)
def labellers(run_id: RunId, queue: QueueDep, intros: IntrosDep, served: RunDep) -> LabellersOut:
    """Per labeller: labels given and used by the last fit, median seconds per label, how far their scores
    sit from the model's predicted scores (RMS and mean, score points) and, with calibration, their map's scale
    and offset; for windows scored more than once (repeats, ``repeat_fraction``), their own test-retest and
    their agreement with others, and the run's (pairs, mean absolute difference, r); ``flags`` says in plain
    words what looks wrong (one label, one score for everything, scores the model cannot explain, a window
    scored far from their own earlier score)."""
    intro = _served_run(run_id, served, intros)
    return run_labellers(queue, run_id, intro.name)


@router.get(
    "/runs/{run_id}/diagnostics",
    dependencies=[Depends(require_token)],
    responses={**NOT_FOUND, **MALFORMED, **TOKEN},
    summary="What the diagnostic plots draw",
)
def diagnostics(run_id: RunId, queue: QueueDep, intros: IntrosDep, served: RunDep) -> DiagnosticsOut:
    """Labels over time and the score histogram of each labeller, and the last fit's predicted score of each
    fitted window against the score it was given."""
    _served_run(run_id, served, intros)
    return run_diagnostics(queue, run_id)
