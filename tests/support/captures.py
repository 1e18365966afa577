"""Small hand-made captures and a tus client, for the ingest tests.

The synthetic renderer (acquisition.synthetic) makes physically meaningful
captures; these are tiny and exact, so a test can break one byte on purpose.
"""

from __future__ import annotations

import base64
import hashlib
import json
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np

from acquisition.imageio import write_exr


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def look_at(centre: np.ndarray) -> list[list[float]]:
    """cam_from_world of a camera at ``centre`` looking at the origin (OpenCV axes)."""
    z = -centre / np.linalg.norm(centre)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.stack([x, y, z])
    t = -rot @ centre
    return np.concatenate([rot, t[:, None]], axis=1).tolist()


def tiny_capture(root: Path, *, n_views: int = 2, n_lights: int = 2, width: int = 32,
                 height: int = 24, fmt: str = "exr", seed: int = 0) -> dict[str, Any]:
    """Write a dome capture (known poses) under ``root``; returns its manifest."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True, exist_ok=True)
    views, images, files = [], [], []
    for v in range(n_views):
        a = 2 * np.pi * v / max(n_views, 1)
        views.append({"id": f"v{v}", "sensor": "cam", "pose": "known",
                      "cam_from_world": look_at(np.array([np.cos(a), np.sin(a), 0.7]))})
        for li in range(n_lights):
            name = f"images/v{v}_l{li}.{fmt}"
            img = rng.random((height, width, 3), dtype=np.float32)
            if fmt == "exr":
                write_exr(root / name, img)
            else:
                cv2.imwrite(str(root / name), (img * 255).astype(np.uint8))
            images.append({"file": name, "view": f"v{v}", "light": f"l{li}", "exposure_s": 0.01})
    lights = [{"id": f"l{i}", "position": [0.5 * np.cos(i), 0.5 * np.sin(i), 1.0],
               "intensity": [1.0, 1.0, 1.0]} for i in range(n_lights)]
    manifest = {
        "format_version": "1.0", "name": "tiny", "rig": {"kind": "dome"},
        "sensors": [{"id": "cam", "model": "PINHOLE", "width": width, "height": height,
                     "params": [40.0, 40.0, width / 2, height / 2]}],
        "views": views, "lights": lights, "images": images, "files": files,
    }
    refresh_files(root, manifest)
    return manifest


def refresh_files(root: Path, manifest: dict[str, Any]) -> None:
    """Recompute the ``files`` list (sizes, digests) from what is on disk."""
    paths = sorted({im["file"] for im in manifest["images"]} | {
        f["path"] for f in manifest.get("files", [])})
    manifest["files"] = [{"path": p, "size": (root / p).stat().st_size, "sha256": sha256(root / p)}
                         for p in paths if (root / p).exists()]


def write_manifest(root: Path, manifest: dict[str, Any]) -> Path:
    path = root / "manifest.json"
    path.write_text(json.dumps(manifest, indent=1))
    return path


def tus_upload(client: httpx.Client, url: str, data: bytes, *, chunk: int = 1 << 20,
               offset: int = 0, checksum: bool = True) -> httpx.Response:
    """PATCH ``data[offset:]`` in chunks; returns the last response."""
    r: httpx.Response | None = None
    while offset < len(data):
        part = data[offset: offset + chunk]
        headers = {"Tus-Resumable": "1.0.0", "Upload-Offset": str(offset),
                   "Content-Type": "application/offset+octet-stream"}
        if checksum:
            headers["Upload-Checksum"] = "sha256 " + base64.b64encode(
                hashlib.sha256(part).digest()).decode()
        r = client.patch(url, content=part, headers=headers)
        if r.status_code != 204:
            return r
        offset = int(r.headers["Upload-Offset"])
    assert r is not None
    return r


def upload_all(client: httpx.Client, created: dict[str, Any], root: Path) -> None:
    for f in created["files"]:
        if f["state"] == "complete":
            continue
        r = tus_upload(client, f["upload_url"], (root / f["path"]).read_bytes())
        assert r.status_code == 204, r.text


#: commit options for tests about ingest alone: queue only the validate job
VALIDATE_ONLY = {"stages": ["validate"]}
