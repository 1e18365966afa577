"""A register job's function for tests that publish a material on a known mesh and texel map
(without running registration): it stores ``mesh.ply`` and ``texels.zarr`` as the real job
does, so the viewer, export and shot routes find them where they look."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from acquisition.registration.geometry import Mesh
from acquisition.registration.outputs import write_ply
from acquisition.texels import TexelMap
from service.jobs.context import JobContext


def register_outputs(mesh: Mesh, texels: TexelMap, result: dict[str, Any] | None = None
                     ) -> Callable[[JobContext], dict[str, Any]]:
    """A job function publishing ``mesh`` and ``texels`` as a register job's artifacts and
    returning ``result`` (default ``{"texels": len(texels)}``)."""

    def register(ctx: JobContext) -> dict[str, Any]:
        d = ctx.attempt_dir("out")
        write_ply(d / "mesh.ply", mesh)
        ctx.put_artifact("mesh.ply", d / "mesh.ply", media_type="application/x-ply")
        texels.save(ctx.attempt_dir("texels.zarr"))
        ctx.put_tree("texels.zarr", ctx.attempt_dir("texels.zarr"))
        return {"texels": len(texels)} if result is None else result

    return register
