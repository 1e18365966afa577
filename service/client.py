"""A Python client of the matacq REST API: what a rig integrator's software calls.

One :class:`Client` per server and token. It does what a rig needs, with the
failures of a real network in mind:

- :meth:`Client.upload_capture` declares a capture from its folder and manifest and
  uploads every file that is not already stored, with the tus protocol: each chunk
  carries its SHA-256 (``Upload-Checksum``), a dropped connection or a 5xx/429 answer is
  retried with exponential backoff, and every retry first asks the server where the file
  stands (``HEAD``), so a resumed upload sends each byte once. ``progress`` sees every
  chunk.
- :meth:`Client.commit` queues the chain; :meth:`Client.follow` streams job changes over
  server-sent events (reconnecting when the stream drops) until every job of interest
  has ended; :meth:`Client.wait` is the same without the stream of events.
- fits, materials and their packages, job artifacts.

Errors the server answers (4xx, and 5xx after the retries) raise :class:`ApiError` with
the documented error body's ``detail`` and ``problems``. Only idempotent requests are
retried (``GET``, ``HEAD``; ``PATCH`` after re-reading the offset); a ``POST`` that fails
on the network is not sent twice.

    with Client("http://127.0.0.1:8000", token) as c:
        cap = c.upload_capture("captures/shell")
        job_ids = c.commit(cap["id"])["jobs"]
        final = c.wait(job_ids)
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import random
import time
from collections.abc import Callable, Generator, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from service.wire import CaptureJSON, HealthJSON, JobJSON, MaterialJSON, ModelJSON, ShareJSON

FINAL_STATES = frozenset({"succeeded", "failed", "cancelled"})
RETRY_STATUS = frozenset({429, 502, 503, 504})
DEFAULT_URL = "http://127.0.0.1:8000"

#: ``progress(name, done_bytes, total_bytes)`` after every chunk of a file
UploadProgress = Callable[[str, int, int], None]


class ApiError(Exception):
    """The server refused a request: its status, ``detail`` and ``problems``."""

    def __init__(self, status: int, detail: str, problems: Sequence[Mapping[str, Any]] = (),
                 method: str = "", path: str = "") -> None:
        self.status = status
        self.detail = detail
        self.problems = [dict(p) for p in problems]
        self.method = method
        self.path = path
        where = f"{method} {path}: " if method else ""
        lines = [f"{where}{status} {detail}"]
        lines += [f"  - {_where(p)}{p.get('reason', '')}" for p in self.problems]
        super().__init__("\n".join(lines))

    @classmethod
    def from_response(cls, r: httpx.Response) -> ApiError:
        try:
            body = r.json()
        except ValueError:
            body = {}
        detail = body.get("detail") if isinstance(body, dict) else None
        problems = body.get("problems") if isinstance(body, dict) else None
        return cls(r.status_code, str(detail or r.reason_phrase or "error"),
                   problems if isinstance(problems, list) else [],
                   r.request.method, r.request.url.path)


@dataclass
class Retry:
    """Exponential backoff with full jitter: attempt k waits U(0, min(cap, base·2^k))."""

    attempts: int = 6
    base_s: float = 0.5
    cap_s: float = 30.0
    rng: random.Random = field(default_factory=random.Random)

    def delays(self) -> Iterator[float]:
        for k in range(self.attempts - 1):
            yield self.rng.uniform(0, min(self.cap_s, self.base_s * 2 ** k))


class Client:
    """A session with one matacq server. ``token``: a bearer token (``read`` to look,
    ``upload`` to send captures and queue fits). Use it as a context manager or call
    :meth:`close`."""

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None, *,
                 timeout_s: float = 60.0, chunk_bytes: int = 8 << 20,
                 retry: Retry | None = None, transport: httpx.BaseTransport | None = None) -> None:
        if chunk_bytes < 1:
            raise ValueError("chunk_bytes must be positive")
        self.url = url.rstrip("/")
        self.chunk_bytes = chunk_bytes
        self.retry = retry or Retry()
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=self.url, headers=headers, transport=transport,
                                 timeout=httpx.Timeout(timeout_s, connect=10.0))

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    # ------------------------------------------------------------------ transport

    def _send(self, method: str, path: str, *, idempotent: bool | None = None,
              ok: Iterable[int] = (), **kw: Any) -> httpx.Response:
        """One request; retried with backoff on network errors and 429/502/503/504 when it is
        idempotent. Raises :class:`ApiError` for an error answer not listed in ``ok``."""
        idempotent = method in ("GET", "HEAD", "OPTIONS") if idempotent is None else idempotent
        delays = self.retry.delays() if idempotent else iter(())
        while True:
            try:
                r = self.http.request(method, path, **kw)
            except httpx.TransportError:
                delay = next(delays, None)
                if delay is None:
                    raise
                time.sleep(delay)
                continue
            if r.status_code in RETRY_STATUS:
                delay = next(delays, None)
                if delay is not None:
                    time.sleep(_retry_after(r, delay))
                    continue
            if r.status_code >= 400 and r.status_code not in set(ok):
                raise ApiError.from_response(r)
            return r

    def _json(self, method: str, path: str, **kw: Any) -> Any:
        return self._send(method, path, **kw).json()

    # ------------------------------------------------------------------ service

    def health(self) -> HealthJSON:
        """``GET /healthz`` (answered whatever the status: a 503 body says what is wrong)."""
        health: HealthJSON = self._json("GET", "/healthz", ok=(503,))
        return health

    # ------------------------------------------------------------------ captures

    def create_capture(self, manifest: Mapping[str, object]) -> CaptureJSON:
        """Declare a capture (``POST /v1/captures``); the answer lists each file's
        ``upload_url`` and whether its bytes are already stored."""
        cap: CaptureJSON = self._json("POST", "/v1/captures", json=manifest)
        return cap

    def capture(self, capture_id: str) -> CaptureJSON:
        cap: CaptureJSON = self._json("GET", f"/v1/captures/{capture_id}")
        return cap

    def captures(self, limit: int = 50) -> list[CaptureJSON]:
        caps: list[CaptureJSON] = self._json("GET", "/v1/captures", params={"limit": limit})["items"]
        return caps

    def delete_capture(self, capture_id: str) -> None:
        self._send("DELETE", f"/v1/captures/{capture_id}", idempotent=True, ok=(404,))

    def upload_file(self, upload_url: str, path: str | os.PathLike[str], *,
                    progress: UploadProgress | None = None, name: str | None = None) -> int:
        """Upload one declared file with tus from wherever the server has it; returns the
        bytes sent. Network failures and 5xx answers are retried after re-reading the
        offset (``HEAD``), so an interrupted upload resumes instead of restarting."""
        path = Path(path)
        total = path.stat().st_size
        label = name or path.name
        sent = 0
        delays = self.retry.delays()
        offset = self._offset(upload_url)
        with open(path, "rb") as fh:
            while True:
                if progress is not None:
                    progress(label, offset, total)
                if offset >= total:
                    return sent
                fh.seek(offset)
                chunk = fh.read(self.chunk_bytes)
                headers = {"Tus-Resumable": "1.0.0", "Upload-Offset": str(offset),
                           "Content-Type": "application/offset+octet-stream",
                           "Upload-Checksum": "sha256 " + base64.b64encode(
                               hashlib.sha256(chunk).digest()).decode()}
                try:
                    r = self.http.patch(upload_url, content=chunk, headers=headers)
                except httpx.TransportError:
                    r = None
                if r is not None and r.status_code == 204:
                    offset = int(r.headers["Upload-Offset"])
                    sent += len(chunk)
                    delays = self.retry.delays()  # progress made: a fresh budget of retries
                    continue
                if r is not None and r.status_code not in RETRY_STATUS | {409, 460}:
                    raise ApiError.from_response(r)
                # lost connection, server busy, offset conflict or a checksum the wire broke:
                # wait, ask where the file stands, go on from there
                delay = next(delays, None)
                if delay is None:
                    if r is None:
                        raise httpx.TransportError(f"upload of {label} failed after retries")
                    raise ApiError.from_response(r)
                time.sleep(delay if r is None else _retry_after(r, delay))
                offset = self._offset(upload_url)

    def _offset(self, upload_url: str) -> int:
        r = self._send("HEAD", upload_url, headers={"Tus-Resumable": "1.0.0"})
        return int(r.headers["Upload-Offset"])

    def upload_capture(self, folder: str | os.PathLike[str],
                       manifest: Mapping[str, Any] | str | os.PathLike[str] | None = None, *,
                       progress: UploadProgress | None = None) -> CaptureJSON:
        """Declare the capture in ``folder`` (its ``manifest.json`` unless ``manifest`` is
        given, as a mapping or a path) and upload each file the server does not already
        have. Returns the capture as the server then reports it."""
        folder = Path(folder)
        if manifest is None:
            manifest = folder / "manifest.json"
        if not isinstance(manifest, Mapping):
            manifest = json.loads(Path(manifest).read_text(encoding="utf-8"))
        assert isinstance(manifest, Mapping)
        missing = [f["path"] for f in manifest.get("files", [])
                   if not (folder / f["path"]).is_file()]
        if missing:
            raise FileNotFoundError(f"{len(missing)} declared file(s) not under {folder}: "
                                    + ", ".join(missing[:5]))
        cap = self.create_capture(manifest)
        for f in cap["files"] or ():
            if f["state"] != "complete":
                self.upload_file(f["upload_url"], folder / f["path"], progress=progress,
                                 name=f["path"])
        return self.capture(cap["id"])

    def commit(self, capture_id: str, options: Mapping[str, object] | None = None) -> CaptureJSON:
        """Check every file and queue the chain (``POST …/commit``); the answer is the
        capture with ``jobs``, the ids of the chain it queued. ``options``: the commit body
        (stages, register, extract, fits)."""
        cap: CaptureJSON = self._json("POST", f"/v1/captures/{capture_id}/commit",
                                      json=options or {})
        return cap

    # ------------------------------------------------------------------ jobs

    def job(self, job_id: str) -> JobJSON:
        job: JobJSON = self._json("GET", f"/v1/jobs/{job_id}")
        return job

    def jobs(self, *, capture_id: str | None = None, state: str | None = None,
             kind: str | None = None, limit: int = 50) -> list[JobJSON]:
        params = {k: v for k, v in {"capture_id": capture_id, "state": state, "kind": kind,
                                    "limit": limit}.items() if v is not None}
        jobs: list[JobJSON] = self._json("GET", "/v1/jobs", params=params)["items"]
        return jobs

    def cancel(self, job_id: str) -> JobJSON:
        job: JobJSON = self._json("POST", f"/v1/jobs/{job_id}/cancel")
        return job

    def retry_job(self, job_id: str) -> JobJSON:
        job: JobJSON = self._json("POST", f"/v1/jobs/{job_id}/retry")
        return job

    def events(self, *, capture_id: str | None = None) -> Generator[tuple[str, Any], None, None]:
        """The server's job events, as ``(event, data)``: first ``("snapshot", [jobs])``,
        then ``("job", job)`` per change. Ends when the server closes the stream."""
        params = {"capture_id": capture_id} if capture_id else {}
        with self.http.stream("GET", "/v1/jobs/events", params=params,
                              timeout=httpx.Timeout(60.0, read=None)) as r:
            if r.status_code >= 400:
                r.read()
                raise ApiError.from_response(r)
            yield from parse_sse(r.iter_lines())

    def follow(self, job_ids: Iterable[str], *, capture_id: str | None = None,
               timeout_s: float | None = None) -> Iterator[JobJSON]:
        """Yield each change of the given jobs (their current state first) until all have
        ended; reconnects when the stream drops. Raises ``TimeoutError`` after
        ``timeout_s``."""
        pending = set(job_ids)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        seen: dict[str, int] = {}
        delays = self.retry.delays()
        while pending:
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"{len(pending)} job(s) still running: {sorted(pending)}")
            try:
                stream = self.events(capture_id=capture_id)
                for event, data in stream:
                    batch: list[JobJSON] = (data if event == "snapshot" else
                                            [data] if event == "job" else [])
                    if event == "snapshot":  # jobs older than the snapshot's window: ask
                        have = {j["id"] for j in batch}
                        batch = batch + [self.job(i) for i in pending - have]
                    for j in batch:
                        if j["id"] not in pending or seen.get(j["id"], -1) >= j["version"]:
                            continue
                        seen[j["id"]] = j["version"]
                        yield j
                        if j["state"] in FINAL_STATES:
                            pending.discard(j["id"])
                    if not pending or (deadline is not None and time.monotonic() > deadline):
                        break
                stream.close()
                delays = self.retry.delays()
            except httpx.TransportError:
                delay = next(delays, None)
                if delay is None:
                    raise
                time.sleep(delay)

    def wait(self, job_ids: Iterable[str], *, capture_id: str | None = None,
             timeout_s: float | None = None,
             on_change: Callable[[JobJSON], None] | None = None) -> dict[str, JobJSON]:
        """Block until every job has ended; returns the final record of each."""
        final: dict[str, JobJSON] = {}
        for j in self.follow(job_ids, capture_id=capture_id, timeout_s=timeout_s):
            if on_change is not None:
                on_change(j)
            if j["state"] in FINAL_STATES:
                final[j["id"]] = j
        return {i: self.job(i) for i in final}  # full records (events may be summaries)

    def artifact(self, job_id: str, name: str, dest: str | os.PathLike[str]) -> Path:
        """Download one output of a job to ``dest``."""
        return self._download(f"/v1/jobs/{job_id}/artifacts/{name}", Path(dest))

    # ------------------------------------------------------------------ fits, materials

    def models(self) -> list[ModelJSON]:
        """``GET /v1/models`` where the server has it."""
        models: list[ModelJSON] = self._json("GET", "/v1/models")
        return models

    def queue_fit(self, capture_id: str, model: str,
                  params: Mapping[str, object] | None = None) -> JobJSON:
        """Queue one more fit of a committed capture's samples; returns the job."""
        job: JobJSON = self._json("POST", f"/v1/captures/{capture_id}/fits",
                                  json={"model": model, "params": dict(params or {})})
        return job

    def fits(self, capture_id: str) -> list[JobJSON]:
        jobs: list[JobJSON] = self._json("GET", f"/v1/captures/{capture_id}/fits")
        return jobs

    def materials(self, *, capture_id: str | None = None, limit: int = 50) -> list[MaterialJSON]:
        params: dict[str, str | int] = {"limit": limit}
        if capture_id:
            params["capture_id"] = capture_id
        items: list[MaterialJSON] = self._json("GET", "/v1/materials", params=params)["items"]
        return items

    def material(self, material_id: str) -> MaterialJSON:
        material: MaterialJSON = self._json("GET", f"/v1/materials/{material_id}")
        return material

    def download_package(self, material_id: str, dest: str | os.PathLike[str]) -> Path:
        """The material package (``.mtqm``: JSON header + arrays) written to ``dest``."""
        return self._download(f"/v1/materials/{material_id}/package", Path(dest))

    def export(self, material_id: str, fmt: str, dest: str | os.PathLike[str], *,
               timeout_s: float | None = None,
               on_change: Callable[[JobJSON], None] | None = None) -> Path:
        """The material exported as ``fmt`` (``glb``, ``exr``: a zip of OpenEXRs, ``npz``)
        written to ``dest``. The server makes it in an export job (queued by the first
        request, answered 202): this waits for that job, with ``on_change`` seeing each of
        its changes, then downloads its output. An export job that failed is queued again
        once; ``ApiError`` (409) when that one fails too."""
        path = f"/v1/materials/{material_id}/export/{fmt}"
        queued_again = False
        while True:
            r = self.http.get(path, headers={"Accept-Encoding": "identity"})
            if r.status_code == 200:
                out = Path(dest)
                out.parent.mkdir(parents=True, exist_ok=True)
                part = out.with_name(out.name + ".part")
                part.write_bytes(r.content)
                part.replace(out)
                return out
            if r.status_code == 409 and not queued_again and "POST" in r.text:
                job: JobJSON = self._json("POST", path)  # the last export failed: once more
                queued_again = True
            elif r.status_code == 202:
                job = r.json()
            else:
                raise ApiError.from_response(r)
            self.wait([job["id"]], timeout_s=timeout_s, on_change=on_change)

    def share(self, material_id: str) -> ShareJSON:
        link: ShareJSON = self._json("POST", f"/v1/materials/{material_id}/shares")
        return link

    def _download(self, path: str, dest: Path) -> Path:
        dest.parent.mkdir(parents=True, exist_ok=True)
        part = dest.with_name(dest.name + ".part")
        for delay in [*self.retry.delays(), None]:
            try:
                with self.http.stream("GET", path) as r:
                    if r.status_code >= 400:
                        r.read()
                        if r.status_code in RETRY_STATUS and delay is not None:
                            time.sleep(delay)
                            continue
                        raise ApiError.from_response(r)
                    with open(part, "wb") as out:
                        for block in r.iter_bytes(1 << 20):
                            out.write(block)
                part.replace(dest)
                return dest
            except httpx.TransportError:
                if delay is None:
                    raise
                time.sleep(delay)
        raise AssertionError("unreachable")  # pragma: no cover

    # ------------------------------------------------------------------ links

    def dashboard_url(self) -> str:
        return f"{self.url}/"

    def material_url(self, material_id: str) -> str:
        return f"{self.url}/v1/materials/{material_id}"


def parse_sse(lines: Iterable[str]) -> Iterator[tuple[str, Any]]:
    """Server-sent events from text lines: ``(event, data)``, data parsed as JSON where it
    is JSON. Comment lines (pings) are skipped; an event ends at a blank line."""
    event, data = "message", list[str]()
    for line in lines:
        line = line.rstrip("\r")
        if not line:
            if data:
                text = "\n".join(data)
                try:
                    yield event, json.loads(text)
                except ValueError:
                    yield event, text
            event, data = "message", []
        elif line.startswith(":"):
            continue
        else:
            key, _, value = line.partition(":")
            value = value[1:] if value.startswith(" ") else value
            if key == "event":
                event = value
            elif key == "data":
                data.append(value)


def _where(problem: Mapping[str, Any]) -> str:
    """``file [field]: `` of a problem, as much of it as it names."""
    parts = [str(problem["file"])] if problem.get("file") else []
    if problem.get("field"):
        parts.append(f"[{problem['field']}]")
    return " ".join(parts) + ": " if parts else ""


def _retry_after(r: httpx.Response, default: float) -> float:
    try:
        return min(60.0, max(0.0, float(r.headers.get("Retry-After", default))))
    except ValueError:
        return default
