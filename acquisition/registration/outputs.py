"""What the ``register`` stage hands on to extraction, and the one place that writes and
reads it.

A registration is five files, under these names in one folder or as job artifacts:

- ``mesh.ply``: the mesh in the rig frame (m), binary PLY with per-face UVs;
- ``texels.zarr``: the texel map on its UV atlas (:class:`~acquisition.texels.TexelMap`);
- ``cameras.json``: one record per view: its sensor, the COLMAP model and parameters as
  registration left them (refined when ``refine_intrinsics``), ``K``, the OpenCV
  distortion, and ``cam_from_world`` (3×4, rig frame) when the view was registered;
- ``points.ply``: the sparse points (rig frame);
- ``report.json``: the registration report (not read back here).

:meth:`RegistrationOutputs.write` writes them, :meth:`RegistrationOutputs.read` reads back
what extraction needs: the poses of the registered views, the lens of every sensor (the
refined one, not the manifest's), the mesh and the texel map.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from acquisition.manifest import CAMERA_MODELS, ResolvedSensor, camera_model_problem
from acquisition.registration.geometry import Mesh
from acquisition.texels import TexelMap

if TYPE_CHECKING:
    from acquisition.registration.pipeline import Registration

F64 = NDArray[np.float64]

MESH = "mesh.ply"
CAMERAS = "cameras.json"
POINTS = "points.ply"
REPORT = "report.json"
TEXELS = "texels.zarr"
CAMERAS_FORMAT = "matacq.cameras/1"


@dataclass
class CameraResult:
    """One view's record in ``cameras.json``."""

    view: str
    sensor: str
    model: str  # COLMAP camera model
    params: F64  # COLMAP params (possibly refined)
    K: F64  # 3×3, COLMAP convention (pixel centres at +0.5)
    distortion: F64  # OpenCV coefficients
    width: int
    height: int
    cam_from_world: F64 | None  # 3×4 in the rig frame; None if not registered
    registered: bool
    pose_source: str  # "manifest", "sfm", "colmap_model", "none"

    def to_json(self) -> dict[str, Any]:
        return {"view": self.view, "sensor": self.sensor, "model": self.model,
                "params": self.params.tolist(), "K": self.K.tolist(),
                "distortion": self.distortion.tolist(), "width": self.width,
                "height": self.height, "registered": self.registered,
                "pose_source": self.pose_source,
                "cam_from_world": None if self.cam_from_world is None
                else self.cam_from_world.tolist()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> CameraResult:
        pose = d.get("cam_from_world")
        return cls(view=str(d["view"]), sensor=str(d["sensor"]), model=str(d["model"]),
                   params=np.asarray(d["params"], dtype=np.float64),
                   K=np.asarray(d["K"], dtype=np.float64),
                   distortion=np.asarray(d["distortion"], dtype=np.float64),
                   width=int(d["width"]), height=int(d["height"]),
                   cam_from_world=None if pose is None else np.asarray(pose, dtype=np.float64),
                   registered=bool(d["registered"]), pose_source=str(d["pose_source"]))

    @property
    def lens(self) -> ResolvedSensor:
        return ResolvedSensor(self.sensor, self.model, self.width, self.height, self.params)


@dataclass(frozen=True)
class Registered:
    """A registration read back: what extraction projects samples with."""

    cameras: dict[str, CameraResult]  # view → its record, registered or not
    mesh: Mesh
    texels: TexelMap

    @property
    def poses(self) -> dict[str, F64]:
        """view → ``cam_from_world`` (3×4, rig frame), registered views only."""
        return {v: c.cam_from_world for v, c in self.cameras.items()
                if c.registered and c.cam_from_world is not None}

    @property
    def sensors(self) -> dict[str, ResolvedSensor]:
        """sensor id → the lens registration left (refined, or the manifest's as given)."""
        return sensors_of(self.cameras)


def sensors_of(cameras: dict[str, CameraResult]) -> dict[str, ResolvedSensor]:
    """One lens per sensor from per-view records; views of one sensor must agree."""
    out: dict[str, ResolvedSensor] = {}
    for c in cameras.values():
        lens = c.lens
        seen = out.setdefault(c.sensor, lens)
        if (seen.model, seen.width, seen.height) != (lens.model, lens.width, lens.height) \
                or not np.array_equal(seen.params, lens.params):
            raise ValueError(f"{CAMERAS}: views of sensor {c.sensor!r} disagree on its lens "
                             f"(view {c.view!r})")
    return out


def read_cameras(path: str | Path) -> dict[str, CameraResult]:
    """The per-view records of a ``cameras.json``; ValueError if it is not one."""
    try:
        doc = json.loads(Path(path).read_text())
        if doc.get("format") != CAMERAS_FORMAT:
            raise ValueError(f"format {doc.get('format')!r}, expected {CAMERAS_FORMAT!r}")
        cams = [CameraResult.from_json(d) for d in doc["views"]]
    except (OSError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ValueError(f"{CAMERAS} cannot be read: {exc}") from None
    for c in cams:
        problem = camera_model_problem(c.model)
        if problem is not None:
            raise ValueError(f"{CAMERAS}: view {c.view!r}: {problem}")
        if len(CAMERA_MODELS[c.model]) != c.params.size:
            raise ValueError(f"{CAMERAS}: view {c.view!r} has camera model {c.model!r} with "
                             f"{c.params.size} params")
    return {c.view: c for c in cams}


@dataclass(frozen=True)
class RegistrationOutputs:
    """Where the files of one registration are (see the module docstring)."""

    mesh: Path
    cameras: Path
    texels: Path
    points: Path | None = None
    report: Path | None = None

    @classmethod
    def in_dir(cls, out_dir: str | Path) -> RegistrationOutputs:
        d = Path(out_dir)
        return cls(mesh=d / MESH, cameras=d / CAMERAS, texels=d / TEXELS, points=d / POINTS,
                   report=d / REPORT)

    @classmethod
    def write(cls, reg: Registration, out_dir: str | Path) -> RegistrationOutputs:
        """Write all five files of ``reg`` into ``out_dir``."""
        out = cls.in_dir(out_dir)
        assert out.points is not None and out.report is not None
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        write_ply(out.mesh, reg.mesh)
        reg.texels.save(out.texels)
        out.report.write_text(json.dumps(reg.report, indent=2) + "\n")
        out.cameras.write_text(json.dumps(
            {"format": CAMERAS_FORMAT, "frame": "rig", "convention":
             "COLMAP/OpenCV; cam_from_world 3x4 maps rig-frame points (m) to the camera; "
             "K with pixel centres at +0.5",
             "views": [c.to_json() for c in reg.cameras.values()]}, indent=2) + "\n")
        write_points_ply(out.points, reg.points)
        return out

    def read(self) -> Registered:
        """Cameras (poses and refined lenses), mesh and texel map; ValueError if
        ``cameras.json`` is not one or its views of one sensor disagree on the lens."""
        cameras = read_cameras(self.cameras)
        sensors_of(cameras)
        return Registered(cameras=cameras, mesh=read_ply(self.mesh),
                          texels=TexelMap.load(self.texels))


def write_ply(path: Path, mesh: Mesh) -> None:
    """Binary little-endian PLY: vertices with normals, faces with ``texcoord`` (6 floats
    per face: u0 v0 u1 v1 u2 v2, v up) when the mesh has UVs — MeshLab's convention."""
    has_uv = mesh.triangle_uvs is not None
    header = ("ply\nformat binary_little_endian 1.0\ncomment matacq registration, rig frame, m\n"
              f"element vertex {mesh.vertices.shape[0]}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property float nx\nproperty float ny\nproperty float nz\n"
              f"element face {mesh.triangles.shape[0]}\n"
              "property list uchar int vertex_indices\n"
              + ("property list uchar float texcoord\n" if has_uv else "") + "end_header\n")
    vert = np.concatenate([mesh.vertices, mesh.vertex_normals], axis=1).astype("<f4")
    dtype = [("n", "u1"), ("i", "<i4", (3,))]
    if has_uv:
        dtype += [("m", "u1"), ("uv", "<f4", (6,))]
    face = np.zeros(mesh.triangles.shape[0], dtype=dtype)
    face["n"] = 3
    face["i"] = mesh.triangles
    if has_uv:
        assert mesh.triangle_uvs is not None
        face["m"] = 6
        face["uv"] = mesh.triangle_uvs.reshape(-1, 6)
    with path.open("wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def write_points_ply(path: Path, points: F64) -> None:
    """Binary little-endian PLY of points only (also when there are none, which Open3D's
    writer refuses: known poses without triangulation have no sparse points)."""
    xyz = np.asarray(points, dtype="<f4").reshape(-1, 3)
    header = ("ply\nformat binary_little_endian 1.0\ncomment matacq sparse points, rig frame, m\n"
              f"element vertex {xyz.shape[0]}\n"
              "property float x\nproperty float y\nproperty float z\nend_header\n")
    with path.open("wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(xyz.tobytes())


def read_ply(path: str | Path) -> Mesh:
    """Read back a :func:`write_ply` file (binary little-endian, as written here)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    head = data[:end].decode("ascii").splitlines()
    nv = int(next(h for h in head if h.startswith("element vertex")).split()[-1])
    nf = int(next(h for h in head if h.startswith("element face")).split()[-1])
    has_uv = any("texcoord" in h for h in head)
    vert = np.frombuffer(data, dtype="<f4", count=nv * 6, offset=end).reshape(nv, 6)
    dtype = [("n", "u1"), ("i", "<i4", (3,))] + ([("m", "u1"), ("uv", "<f4", (6,))]
                                                  if has_uv else [])
    face = np.frombuffer(data, dtype=np.dtype(dtype), count=nf, offset=end + nv * 24)
    return Mesh(vert[:, :3].astype(np.float64), face["i"].astype(np.int32),
                vert[:, 3:].astype(np.float64),
                face["uv"].reshape(-1, 3, 2).astype(np.float64) if has_uv else None)
