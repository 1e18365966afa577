"""The ``matacq`` verbs that talk to a server over REST (through :mod:`service.client`).

Every verb takes ``--url`` (or ``MATACQ_URL``, default ``http://127.0.0.1:8000``) and
``--token`` (or ``MATACQ_TOKEN``). Errors the server answers are printed with its
``detail`` and each problem, and exit with status 1; a server that cannot be reached
exits with status 3.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import httpx
import typer

from acquisition import rig as rigs
from service.client import DEFAULT_URL, ApiError, Client
from service.wire import JobJSON

capture_app = typer.Typer(no_args_is_help=True, help="Captures on a server.")
jobs_app = typer.Typer(no_args_is_help=True, help="Follow and steer a server's jobs.")
materials_app = typer.Typer(no_args_is_help=True, help="A server's materials.")

Url = Annotated[str, typer.Option("--url", envvar="MATACQ_URL", help="The server's address.")]
Token = Annotated[str | None, typer.Option("--token", envvar="MATACQ_TOKEN", show_default=False,
                                           help="An API token (upload scope to send captures).")]


@contextmanager
def _session(url: str, token: str | None) -> Iterator[Client]:
    """A client whose failures end the command with a message instead of a traceback."""
    try:
        with Client(url, token) as c:
            yield c
    except ApiError as exc:
        typer.echo(f"matacq: {exc}", err=True)
        if exc.status == 401:
            typer.echo("  (give a token with --token or MATACQ_TOKEN; an operator makes one "
                       "with `matacq tokens create --scope upload`)", err=True)
        raise typer.Exit(1) from None
    except httpx.TransportError as exc:
        typer.echo(f"matacq: cannot reach {url}: {exc}. Is the server running (`make serve`)?",
                   err=True)
        raise typer.Exit(3) from None


# ---------------------------------------------------------------------- progress display


def _bar(fraction: float, width: int = 24) -> str:
    n = max(0, min(width, int(round(fraction * width))))
    return "[" + "#" * n + "." * (width - n) + "]"


class UploadBar:
    """One line per file, rewritten in place on a terminal; a line per 10 % otherwise."""

    def __init__(self, out: Any = None) -> None:
        self.out = out or sys.stderr
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self.last: dict[str, int] = {}

    def __call__(self, name: str, done: int, total: int) -> None:
        frac = done / total if total else 1.0
        step = int(frac * 10)
        if self.tty:
            end = "\n" if done >= total else ""
            self.out.write(f"\r{_bar(frac)} {frac:4.0%} {name} ({done}/{total} B)\033[K{end}")
        elif self.last.get(name, -1) != step:
            self.out.write(f"{_bar(frac)} {frac:4.0%} {name}\n")
        self.last[name] = step
        self.out.flush()


class JobBoard:
    """The jobs being followed, a line each. On a terminal the block is redrawn in place;
    otherwise each change is printed as a line of its own (logs stay readable)."""

    def __init__(self, out: Any = None) -> None:
        self.out = out or sys.stdout
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self.jobs: dict[str, JobJSON] = {}
        self.drawn = 0

    @staticmethod
    def line(j: JobJSON) -> str:
        p = float(j.get("progress") or 0.0)
        msg = j.get("error") if j["state"] == "failed" else j.get("message")
        model = (j.get("params") or {}).get("model")
        kind = f"{j['kind']}:{model}" if model else j["kind"]
        return f"{j['id'][:8]} {kind:18} {j['state']:10} {_bar(p)} {p:4.0%}  {msg or ''}"

    def update(self, j: JobJSON) -> None:
        self.jobs[j["id"]] = j
        if not self.tty:
            self.out.write(self.line(j) + "\n")
        else:
            if self.drawn:
                self.out.write(f"\033[{self.drawn}F")
            for job in self.jobs.values():
                self.out.write(self.line(job) + "\033[K\n")
            self.drawn = len(self.jobs)
        self.out.flush()


def _follow(c: Client, job_ids: list[str], capture_id: str | None = None,
            timeout_s: float | None = None) -> dict[str, JobJSON]:
    board = JobBoard()
    final = c.wait(job_ids, capture_id=capture_id, timeout_s=timeout_s, on_change=board.update)
    return final


def _parse_params(pairs: list[str]) -> dict[str, object]:
    """``k=v`` pairs; ``v`` is read as JSON where it is JSON (``4``, ``[8,8]``, ``true``),
    as a string otherwise."""
    out: dict[str, object] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"--param {pair!r}: expected key=value")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
    return out


def _object(value: object) -> Mapping[str, object]:
    """``value`` if it is a JSON object, else an empty one (a field the server left out)."""
    return value if isinstance(value, dict) else {}


def _summary(job: JobJSON) -> str:
    """One line of a finished fit: model, held-out errors and warnings."""
    res = _object(job.get("result"))
    held = _object(res.get("heldout"))
    per = _object(held.get("per_image"))
    relit = _object(held.get("relit"))
    parts = [f"model {res.get('model') or (job.get('params') or {}).get('model')}"]
    if per.get("rel_rms_median") is not None:
        parts.append(f"held-out samples rel. RMS median {per['rel_rms_median']:.1%} "
                     f"(p90 {per.get('rel_rms_p90', float('nan')):.1%})")
    if relit.get("rel_rms_median") is not None:
        parts.append(f"held-out images relit rel. RMS median {relit['rel_rms_median']:.1%}")
    if isinstance(size := res.get("package_bytes"), int | float) and size:
        parts.append(f"package {size / 1e6:.2f} MB")
    stop = res.get("early_stopping")
    if isinstance(stop, Mapping) and stop.get("stopped_early"):
        parts.append(f"stopped early at iteration {stop['stopped_at']} (kept iteration "
                     f"{stop['best_iteration']}, held-out SER {stop['best_heldout_ser']:.3g})")
    return ", ".join(parts)


def _echo_warnings(report: Mapping[str, object] | None) -> None:
    """A fit's warnings, one line each on stderr (stdout stays the JSON or summary)."""
    warnings = (report or {}).get("warnings")
    for w in warnings if isinstance(warnings, list) else []:
        typer.echo(f"warning: {w}", err=True)


def _exit_on_failure(final: dict[str, JobJSON]) -> None:
    bad = [j for j in final.values() if j["state"] != "succeeded"]
    for j in bad:
        err = j.get("error") or j.get("message") or ""
        typer.echo(f"job {j['id']} ({j['kind']}) {j['state']}: {err}", err=True)
    if bad:
        raise typer.Exit(1)


# ---------------------------------------------------------------------- captures


@capture_app.command("upload")
def capture_upload(
    folder: Annotated[Path, typer.Argument(help="The capture folder (images, calibration …)")],
    manifest: Annotated[Path | None, typer.Option(help="The manifest (default: FOLDER/manifest.json)")] = None,
    commit: Annotated[bool, typer.Option(help="Commit after the upload (queue the pipeline)")] = False,
    options: Annotated[str | None, typer.Option(help="With --commit: the commit body as JSON")] = None,
    follow: Annotated[bool, typer.Option(help="With --commit: follow the jobs until they end")] = True,
    url: Url = DEFAULT_URL,
    token: Token = None,
) -> None:
    """Declare a capture and upload its files (resumable; retried); optionally commit."""
    body = json.loads(options) if options else None
    with _session(url, token) as c:
        cap = c.upload_capture(folder, manifest, progress=UploadBar())
        typer.echo(f"capture {cap['id']} {cap['state']}: {cap['files_complete']}/"
                   f"{cap['files_total']} files")
        if commit:
            jobs = c.commit(cap["id"], body)["jobs"] or []
            typer.echo(f"committed: {len(jobs)} job(s) queued")
            if follow:
                _exit_on_failure(_follow(c, jobs, capture_id=cap["id"]))


@capture_app.command("list")
def capture_list(url: Url = DEFAULT_URL, token: Token = None, limit: int = 50) -> None:
    """List captures, newest first."""
    with _session(url, token) as c:
        for cap in c.captures(limit):
            typer.echo(f"{cap['id']}  {cap['rig_kind']:8} {cap['state']:10} {cap['name']}")


@capture_app.command("show")
def capture_show(capture_id: str, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """One capture as JSON."""
    with _session(url, token) as c:
        typer.echo(json.dumps(c.capture(capture_id), indent=2))


@capture_app.command("commit")
def capture_commit(
    capture_id: str,
    options: Annotated[str | None, typer.Option(help="The commit body as JSON")] = None,
    follow: bool = True, url: Url = DEFAULT_URL, token: Token = None,
) -> None:
    """Queue the processing chain of an uploaded capture."""
    body = json.loads(options) if options else None
    with _session(url, token) as c:
        jobs = c.commit(capture_id, body)["jobs"] or []
        typer.echo(f"committed: {len(jobs)} job(s) queued")
        if follow:
            _exit_on_failure(_follow(c, jobs, capture_id=capture_id))


# ---------------------------------------------------------------------- jobs


@jobs_app.command("list")
def jobs_list(
    state: Annotated[str | None, typer.Option()] = None,
    kind: Annotated[str | None, typer.Option()] = None,
    capture: Annotated[str | None, typer.Option()] = None,
    limit: int = 50,
    as_json: Annotated[bool, typer.Option("--json")] = False,
    url: Url = DEFAULT_URL, token: Token = None,
) -> None:
    """List a server's jobs, newest first."""
    with _session(url, token) as c:
        rows = c.jobs(capture_id=capture, state=state, kind=kind, limit=limit)
    if as_json:
        typer.echo(json.dumps({"items": rows}, indent=2))
        return
    for r in rows:
        typer.echo(JobBoard.line(r))
    typer.echo(f"{len(rows)} job(s)")


@jobs_app.command("show")
def jobs_show(job_id: str, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """One job as JSON."""
    with _session(url, token) as c:
        job = c.job(job_id)
    typer.echo(json.dumps(job, indent=2))
    _echo_warnings(job.get("result"))


@jobs_app.command("follow")
def jobs_follow(
    job_ids: Annotated[list[str] | None, typer.Argument(help="Jobs to follow")] = None,
    capture: Annotated[str | None, typer.Option(help="Follow every job of this capture")] = None,
    timeout: Annotated[float | None, typer.Option(help="Give up after this many seconds")] = None,
    url: Url = DEFAULT_URL, token: Token = None,
) -> None:
    """Live progress of jobs until they end (exit status 1 if one did not succeed)."""
    with _session(url, token) as c:
        ids = list(job_ids or [])
        if capture:
            ids += [j["id"] for j in c.jobs(capture_id=capture, limit=500)]
        if not ids:
            raise typer.BadParameter("name a job or --capture")
        try:
            final = _follow(c, sorted(set(ids)), capture_id=capture, timeout_s=timeout)
        except TimeoutError as exc:
            typer.echo(f"matacq: {exc}", err=True)
            raise typer.Exit(2) from None
    _exit_on_failure(final)


@jobs_app.command("cancel")
def jobs_cancel(job_id: str, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Cancel a queued job, or ask a running one to stop."""
    with _session(url, token) as c:
        j = c.cancel(job_id)
    typer.echo(f"{j['id']} {j['state']} ({j['message']})")


@jobs_app.command("retry")
def jobs_retry(job_id: str, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Requeue a failed or cancelled job."""
    with _session(url, token) as c:
        j = c.retry_job(job_id)
    typer.echo(f"{j['id']} {j['state']}")


def fit(
    capture_id: Annotated[str, typer.Argument(help="A committed, extracted capture")],
    model: Annotated[str, typer.Argument(help="microfacet, ssf, or a dense-tensor model")],
    param: Annotated[list[str] | None, typer.Option("--param", "-p", help="key=value (JSON values)")] = None,
    follow: bool = True, url: Url = DEFAULT_URL, token: Token = None,
) -> None:
    """Queue one more fit of a capture's samples (and follow it)."""
    params = _parse_params(param or [])
    with _session(url, token) as c:
        job = c.queue_fit(capture_id, model, params)
        typer.echo(f"fit {job['id']} queued")
        if follow:
            final = _follow(c, [job["id"]], capture_id=capture_id)
            _exit_on_failure(final)
            typer.echo(_summary(final[job["id"]]))
            _echo_warnings(final[job["id"]].get("result"))


# ---------------------------------------------------------------------- materials


@materials_app.command("list")
def materials_list(capture: Annotated[str | None, typer.Option()] = None, limit: int = 50,
                   url: Url = DEFAULT_URL, token: Token = None) -> None:
    """List materials (results of succeeded fits), newest first."""
    with _session(url, token) as c:
        for m in c.materials(capture_id=capture, limit=limit):
            typer.echo(f"{m['id']}  {m['model']:12} {m['size'] / 1e6:8.2f} MB  capture {m['capture_id']}")


@materials_app.command("show")
def materials_show(material_id: str, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """One material (header and fit report) as JSON."""
    with _session(url, token) as c:
        mat = c.material(material_id)
    typer.echo(json.dumps(mat, indent=2))
    _echo_warnings(mat.get("report"))


EXPORT_FORMATS = ("package", "glb", "exr", "npz")
EXPORT_SUFFIX = {"package": "mtqm", "glb": "glb", "exr": "exr.zip", "npz": "npz"}


def _export(material_id: str, fmt: str, out: Path | None, timeout: float | None, url: str,
            token: str | None) -> None:
    if fmt not in EXPORT_FORMATS:
        raise typer.BadParameter(f"--format must be one of {', '.join(EXPORT_FORMATS)}")
    dest = out or Path(f"{material_id}.{EXPORT_SUFFIX[fmt]}")
    with _session(url, token) as c:
        if fmt == "package":
            c.download_package(material_id, dest)
        else:
            board = JobBoard(sys.stderr)
            c.export(material_id, fmt, dest, timeout_s=timeout, on_change=board.update)
    typer.echo(f"{dest} ({dest.stat().st_size} bytes)")


ExportOut = Annotated[Path | None, typer.Option(help="File to write (default ID.mtqm, ID.glb, "
                                                "ID.exr.zip or ID.npz)")]
ExportTimeout = Annotated[float | None, typer.Option(help="Give up waiting for the export "
                                                     "job after this many seconds")]


@materials_app.command("export")
def materials_export(material_id: str,
                     format: Annotated[str, typer.Option(
                         "--format", "-f", help="package (the .mtqm as stored), glb (glTF "
                         "2.0 with a GGX lobe per texel), exr (a zip of OpenEXR factor "
                         "textures and a JSON sidecar) or npz (the arrays)")] = "package",
                     out: ExportOut = None, timeout: ExportTimeout = None,
                     url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Download the material: its package, or an export the server makes in a job (the
    job's progress is shown until it is done)."""
    _export(material_id, format, out, timeout, url, token)


def export(material_id: Annotated[str, typer.Argument(help="A material (a succeeded fit)")],
           format: Annotated[str, typer.Argument(help="glb, exr, npz or package")],
           out: ExportOut = None, timeout: ExportTimeout = None,
           url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Export a material as glb, exr or npz (made by an export job on the server, whose
    progress is shown), or download its package."""
    _export(material_id, format, out, timeout, url, token)


@materials_app.command("open")
def materials_open(material_id: str, url: Url = DEFAULT_URL, token: Token = None) -> None:
    """Print where to look at a material (its page and the dashboard)."""
    with _session(url, token) as c:
        c.material(material_id)  # it exists and the token may read it
        typer.echo(c.material_url(material_id))
        typer.echo(c.dashboard_url())


# ---------------------------------------------------------------------- demo


def _local_token(url: str) -> str | None:
    """An upload token from this machine's database, for a server on this machine: the
    README's serve command then needs no token set by hand for ``matacq demo``."""
    host = httpx.URL(url).host
    if host not in ("127.0.0.1", "localhost", "::1"):
        return None
    from service.settings import load_settings
    from storage import tokens as tokrepo
    from storage.db import Database

    settings = load_settings()
    if settings.db_url.startswith("sqlite") and not (settings.data_dir / "matacq.db").exists():
        return None
    with Database(settings.db_url).session() as s:
        _tok, secret = tokrepo.create_token(s, ["upload"], "matacq demo")
    return str(secret)


def demo(
    rig: Annotated[str, typer.Option(help=f"Rig kind: {rigs.names()}")] = rigs.RigKind.DOME.value,
    size: Annotated[str, typer.Option(help="tiny, small or medium")] = "tiny",
    out: Annotated[Path | None, typer.Option(help="Where to render the capture (default: a temporary folder)")] = None,
    timeout: Annotated[float, typer.Option(help="Give up after this many seconds")] = 3600.0,
    url: Url = DEFAULT_URL, token: Token = None,
) -> None:
    """Render a synthetic capture, upload it as a rig would, run the pipeline and the
    default fits of the rig on the server, and print the held-out errors and where to look."""
    from acquisition.synthetic import SIZES, render_capture

    if rig not in set(rigs.RigKind):
        raise typer.BadParameter(f"--rig must be {rigs.names()}")
    if size not in SIZES:
        raise typer.BadParameter(f"--size must be one of {sorted(SIZES)}")
    if token is None:
        token = _local_token(url)
        if token is not None:
            typer.echo("using a new upload token from this machine's database ('matacq demo')")
    t0 = time.monotonic()
    with _session(url, token) as c:
        c.health()
        with tempfile.TemporaryDirectory(prefix="matacq-demo-") as tmp:
            folder = out or Path(tmp)
            typer.echo(f"rendering a {size} {rig} capture into {folder} …")
            manifest = render_capture(rig, folder, size=size, seed=0)
            cap = c.upload_capture(manifest.parent, manifest, progress=UploadBar())
        typer.echo(f"capture {cap['id']} uploaded ({cap['total_bytes'] / 1e6:.1f} MB); committing")
        jobs = c.commit(cap["id"])["jobs"] or []
        final = _follow(c, jobs, capture_id=cap["id"], timeout_s=timeout)
        _exit_on_failure(final)
        fits = [j for j in final.values() if j["kind"] == "fit"]
        for j in fits:
            typer.echo(f"material {j['id']}: {_summary(j)}")
            warnings = _object(j.get("result")).get("warnings")
            for w in warnings if isinstance(warnings, list) else []:
                typer.echo(f"  warning: {w}")
            typer.echo(f"  {c.material_url(j['id'])}")
        typer.echo(f"dashboard: {c.dashboard_url()}  ({time.monotonic() - t0:.0f} s in all)")
