"""The ``matacq`` command line."""

from __future__ import annotations

import json
import logging
import sys
from typing import TYPE_CHECKING, Annotated

import typer

from acquisition import rig as rigs
from service import __version__
from service import cli_remote as remote
from service.settings import load_settings

if TYPE_CHECKING:
    from service.settings import Settings
    from storage.db import Database
    from storage.models import Job

app = typer.Typer(no_args_is_help=True, add_completion=False, help="matacq: captures in, materials out.")
db_app = typer.Typer(no_args_is_help=True, help="Database schema (this machine's database).")
tokens_app = typer.Typer(no_args_is_help=True, help="API tokens (this machine's database).")
local_app = typer.Typer(no_args_is_help=True, help="Operator verbs on this machine's database "
                        "(MATACQ_DATA_DIR / MATACQ_DATABASE_URL), no server needed.")
local_jobs_app = typer.Typer(no_args_is_help=True, help="Inspect and steer jobs in the database.")
app.add_typer(db_app, name="db")
app.add_typer(tokens_app, name="tokens")
app.add_typer(local_app, name="local")
local_app.add_typer(local_jobs_app, name="jobs")
app.add_typer(remote.capture_app, name="capture")
app.add_typer(remote.jobs_app, name="jobs")
app.add_typer(remote.materials_app, name="materials")
app.command("fit")(remote.fit)
app.command("export")(remote.export)
app.command("demo")(remote.demo)


#: The rig kinds whose views may come without poses (``matacq synth --poses unknown``).
_POSELESS = rigs.names(rigs.kinds_where(lambda p: not p.needs_view_poses))


def _db() -> tuple[Settings, Database]:
    from storage import migrate
    from storage.db import Database

    settings = load_settings()
    migrate.upgrade(settings.db_url)
    return settings, Database(settings.db_url)


@app.command()
def version() -> None:
    """Print the version."""
    typer.echo(__version__)


@app.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Overrides MATACQ_HOST")] = None,
    port: Annotated[int | None, typer.Option(help="Overrides MATACQ_PORT")] = None,
) -> None:
    """Upgrade the database, start the executor and job runner, and serve the API."""
    import uvicorn

    from service.app import create_app, ensure_first_admin_token
    from service.services import Services

    overrides = {k: v for k, v in {"host": host, "port": port}.items() if v is not None}
    settings = load_settings(**overrides)
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    services = Services.open(settings, executor=False)
    logging.getLogger("alembic").setLevel(logging.WARNING)
    first = None if settings.admin_token else ensure_first_admin_token(services)
    if first:
        typer.echo("=" * 72)
        typer.echo("First start: an admin token was created. It is shown only this once:")
        typer.echo(f"  {first}")
        typer.echo("=" * 72)
    uvicorn.run(create_app(settings), host=settings.host, port=settings.port,
                log_level=settings.log_level)


@db_app.command("upgrade")
def db_upgrade(revision: str = "head") -> None:
    """Apply migrations up to REVISION (default: the newest)."""
    from storage import migrate

    settings = load_settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    migrate.upgrade(settings.db_url, revision)
    typer.echo(f"database at revision {migrate.current_revision(settings.db_url)}")


def _job_dict(job: Job) -> dict[str, object]:
    from service.services import render_job

    return render_job(job)


@local_jobs_app.command("list")
def jobs_list(
    state: Annotated[str | None, typer.Option()] = None,
    kind: Annotated[str | None, typer.Option()] = None,
    capture: Annotated[str | None, typer.Option()] = None,
    limit: int = 50,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """List jobs, newest first."""
    from storage import jobs as jobrepo
    from storage.models import JobState

    if state is not None and state not in set(JobState):
        raise typer.BadParameter(f"one of {', '.join(JobState)}", param_hint="--state")
    _, db = _db()
    with db.session() as s:
        items, total = jobrepo.list_jobs(s, state=JobState(state) if state else None, kind=kind,
                                         capture_id=capture, limit=limit)
        rows = [_job_dict(j) for j in items]
    if as_json:
        typer.echo(json.dumps({"items": rows, "total": total}, indent=2))
        return
    typer.echo(f"{'id':32}  {'kind':12} {'state':10} {'progress':>8}  message")
    for r in rows:
        typer.echo(f"{r['id']:32}  {r['kind']:12} {r['state']:10} {r['progress']:8.0%}  {r['message']}")
    typer.echo(f"{len(rows)} of {total} job(s)")


@local_jobs_app.command("show")
def jobs_show(job_id: str) -> None:
    """Show one job as JSON."""
    from storage import jobs as jobrepo

    _, db = _db()
    with db.session() as s:
        try:
            typer.echo(json.dumps(_job_dict(jobrepo.get_job(s, job_id)), indent=2))
        except jobrepo.NotFound:
            typer.echo(f"no job {job_id}", err=True)
            raise typer.Exit(1) from None


@local_jobs_app.command("cancel")
def jobs_cancel(job_id: str) -> None:
    """Cancel a queued job, or ask a running one to stop."""
    from storage import jobs as jobrepo

    _, db = _db()
    try:
        job = jobrepo.request_cancel(db, job_id)
    except (jobrepo.NotFound, jobrepo.InvalidTransition) as exc:
        typer.echo(f"cannot cancel: {exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"{job.id} {job.state} ({job.message})")


@local_jobs_app.command("retry")
def jobs_retry(job_id: str) -> None:
    """Requeue a failed or cancelled job."""
    from storage import jobs as jobrepo

    settings, db = _db()
    try:
        job = jobrepo.retry(db, job_id, settings.job_max_attempts)
    except (jobrepo.NotFound, jobrepo.InvalidTransition) as exc:
        typer.echo(f"cannot retry: {exc}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"{job.id} {job.state}")


@tokens_app.command("create")
def tokens_create(
    scope: Annotated[list[str], typer.Option(help="read, upload or admin (repeatable)")],
    name: str = "",
) -> None:
    """Create an API token and print its secret (shown only once)."""
    from storage import tokens as tokrepo

    _, db = _db()
    try:
        with db.session() as s:
            tok, secret = tokrepo.create_token(s, scope, name)
    except ValueError as exc:
        typer.echo(str(exc), err=True)
        raise typer.Exit(2) from None
    typer.echo(json.dumps({"id": tok.id, "scopes": tok.scopes, "token": secret}))


@tokens_app.command("list")
def tokens_list() -> None:
    """List tokens (never their secrets)."""
    from storage import tokens as tokrepo

    _, db = _db()
    with db.session() as s:
        for t in tokrepo.list_tokens(s):
            typer.echo(f"{t.id}  {','.join(t.scopes):18} {'revoked' if t.revoked else 'active':8} {t.name}")


@tokens_app.command("revoke")
def tokens_revoke(token_id: str) -> None:
    """Revoke a token by id."""
    from storage import tokens as tokrepo

    _, db = _db()
    with db.session() as s:
        if not tokrepo.revoke(s, token_id):
            typer.echo(f"no token {token_id}", err=True)
            raise typer.Exit(1)
    typer.echo(f"revoked {token_id}")


@app.command()
def synth(
    rig: Annotated[str, typer.Option(help=f"Rig kind: {rigs.names()}")],
    out: Annotated[str, typer.Option(help="Folder to write the capture into")],
    size: Annotated[str, typer.Option(help="tiny, small or medium")] = "tiny",
    seed: int = 0,
    noise: Annotated[float, typer.Option(help="Gaussian pixel noise, relative")] = 0.0,
    brackets: Annotated[str, typer.Option(help="LDR exposure times, e.g. 0.0625,0.25,1")] = "",
    poses: Annotated[str, typer.Option(help=f"known, approximate or unknown ({_POSELESS})")
                     ] = "known",
    geometry: Annotated[str, typer.Option(help="none, rig or unknown: also upload the mesh")] = "none",
    views: Annotated[int | None, typer.Option(help="Override the number of views")] = None,
    lights: Annotated[int | None, typer.Option(help="Override the number of lights")] = None,
) -> None:
    """Render a synthetic capture of a known material (manifest + images + ground_truth/)."""
    from typing import get_args

    from acquisition.synthetic import SIZES, GeometryMode, PoseMode, render_capture

    pose_modes: dict[str, PoseMode] = {m: m for m in get_args(PoseMode)}
    geometry_modes: dict[str, GeometryMode] = {m: m for m in get_args(GeometryMode)}

    if rig not in set(rigs.RigKind):
        raise typer.BadParameter(f"--rig must be {rigs.names()}")
    if size not in SIZES:
        raise typer.BadParameter(f"--size must be one of {sorted(SIZES)}")
    if poses not in pose_modes:
        raise typer.BadParameter(f"--poses must be one of {sorted(pose_modes)}")
    if geometry not in geometry_modes:
        raise typer.BadParameter(f"--geometry must be one of {sorted(geometry_modes)}")
    br = tuple(float(x) for x in brackets.split(",") if x.strip()) or None
    path = render_capture(rig, out, size=size, seed=seed, noise=noise, brackets=br,
                          poses=pose_modes[poses], geometry=geometry_modes[geometry],
                          n_views=views, n_lights=lights)
    typer.echo(str(path))


@app.command()
def openapi() -> None:
    """Print the OpenAPI schema (JSON)."""
    from service.app import openapi_schema

    typer.echo(json.dumps(openapi_schema(), indent=2))


def main() -> None:
    try:
        app()
    except SystemExit:
        raise
    except Exception as exc:  # settings errors and the like: a message, not a trace
        typer.echo(f"matacq: {exc}", err=True)
        sys.exit(1)


if __name__ == "__main__":
    main()
