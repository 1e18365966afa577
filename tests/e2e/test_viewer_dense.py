"""The viewer draws the dense models (pca, tucker, cp) between the captured directions as
``fitting.tensor.directional`` evaluates them (web/viewer/models/dense.js, CPU and GLSL).

On the quad of ``test_viewer`` (its microfacet material as the truth), a dense capture of
6 views × 6 lights is the truth at every texel's local directions; each model is fitted to
it, rewritten as a directional material (``interpolate``) and published as the fit job
packages it (the model's arrays, ``directional/*`` and ``header.meta.directional``). What
is under test is that the viewer draws that material as ``DirectionalMaterial.predict``
evaluates it, not the fit's fidelity.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest

from acquisition.jsonable import jsonable
from acquisition.relight import Surface
from acquisition.texels import TexelMap
from fitting.tensor import CP, PCA, Tucker, directional
from service.jobs.context import JobContext
from storage.materials import PACKAGE
from storage.package import split_model_arrays, write_package
from tests.e2e.test_viewer import (
    EV,
    EYE,
    FOVY,
    LIGHTS,
    SIZE,
    SUB,
    TARGET,
    _open,
    _publish,
    _render,
    expected,
    local_pairs,
    quad_material,
)
from tests.integration.conftest import ADMIN, Deployment

pytestmark = [pytest.mark.browser, pytest.mark.slow]
__all__ = ["quad_material"]  # the fixture, shared with test_viewer

MODELS = {"pca": lambda: PCA(rank=3), "tucker": lambda: Tucker(ranks=[4, 4, 8, 3]),
          "cp": lambda: CP(rank=6, max_iter=30)}


def _world_dirs(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    el, az = np.radians(rng.uniform(25, 75, n)), rng.uniform(0, 2 * np.pi, n)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)


def _dense_material(texels: TexelMap, truth: Any, name: str) -> tuple[Any, Any]:
    """The model fitted to the truth's dense capture, and its directional material."""
    R = np.stack([texels.tangent, texels.bitangent, texels.normal], 1).astype(np.float64)
    wo = np.einsum("tij,vj->vti", R, _world_dirs(6, 1))
    wi = np.einsum("tij,lj->lti", R, _world_dirs(6, 2))
    V, L, T = wo.shape[0], wi.shape[0], len(texels)
    v, li, t = (i.ravel() for i in np.meshgrid(np.arange(V), np.arange(L), np.arange(T),
                                                 indexing="ij"))
    X = truth.predict(t, wi[li, t], wo[v, t]).reshape(V, L, T, 3)
    model = MODELS[name]().fit(X)
    return model, directional.interpolate(model, wo, wi, np.ones((V, L, T)), sweeps=2)


def _publish_dense(services: Any, register: str, name: str, model: Any, mat: Any) -> str:
    def fit(ctx: JobContext) -> dict[str, Any]:  # as service/jobs/fits.py packages it
        arrays, meta = split_model_arrays(model.to_arrays())
        arrays.update(mat.to_arrays())
        meta["directional"] = mat.meta()
        buf = io.BytesIO()
        write_package(buf, model=name, arrays=arrays, meta=jsonable(meta))
        ctx.put_artifact(PACKAGE, buf.getvalue(), media_type="application/vnd.matacq.material",
                         meta={"model": name})
        return {"model": name}

    return _publish(services, "fit", {"model": name, "params": {}}, [register], fit)


@pytest.mark.parametrize("name", list(MODELS))
def test_dense_viewer_pixels_are_the_python_material(embedded: Deployment, page: Any,
                                                     quad_material: dict[str, Any],
                                                     name: str) -> None:
    texels: TexelMap = quad_material["texels"]
    model, m = _dense_material(texels, quad_material["model"], name)
    with embedded.services.db.session() as s:  # the quad's registration job
        from storage.models import Job, JobParent

        fit_job = s.get(Job, quad_material["id"])
        assert fit_job is not None
        register = s.query(JobParent).filter_by(job_id=fit_job.id).one().parent_id
    mid = _publish_dense(embedded.services, register, name, model, m)
    with embedded.client() as c:
        assert c.get(f"/v1/materials/{mid}").json()["viewer_url"] == f"/viewer/{mid}"
    _open(page, embedded.base_url + f"/viewer/{mid}#token={ADMIN}")
    assert page.evaluate("window.viewer.atlas.model") == name
    assert page.evaluate("window.viewer.atlas.K") == m.K
    w, h = SIZE
    page.evaluate("([w, h, e, t, f, ev]) => { window.viewer.resize(w, h);"
                  " window.viewer.set({camera: {eye: e, target: t, fovy: f}, exposure: ev}); }",
                  [w, h, EYE.tolist(), TARGET.tolist(), FOVY, EV])

    # models/dense.js on the CPU is DirectionalMaterial.predict at 1000 random
    # (texel, ωi, ωo), local frame; θh = 0 and grazing pairs included
    n = 1000
    rng, wi, wo = local_pairs(n)
    tex = rng.integers(0, len(texels), n)
    js = np.asarray(page.evaluate(
        "([t, wi, wo]) => t.map((x, k) => window.viewer.atlas.localValue(x, wi[k], wo[k]))",
        [tex.tolist(), wi.tolist(), wo.tolist()]))
    want = m.predict(tex, wi, wo)
    # the package is float32: ~1e-7 relative; 1e-4 of the largest value is the bound
    rel = np.abs(js - want).max() / np.abs(want).max()
    assert rel < 1e-4, f"JS CPU evaluation off by {rel:.2g} (relative to the largest value)"

    surface: Surface = quad_material["surface"]
    shown = []
    for light in LIGHTS:
        want_px, inner = expected(surface, m, light)
        assert inner.sum() > 0.4 * w * h and (want_px[inner] < 0.98).mean() > 0.95
        flt, u8 = _render(page, light)
        # as the SSF's (test_viewer): the table is piecewise linear in sqrt(θh), with a
        # cusp at the mirror direction, so each pixel is held to 5e-4 beyond how far the
        # reference moves within ±1/32 px, and the smooth pixels to 1e-3 flat
        spread = np.zeros_like(want_px)
        for shift in ((SUB, 0.0), (-SUB, 0.0), (0.0, SUB), (0.0, -SUB)):
            spread = np.maximum(spread, np.abs(expected(surface, m, light, shift)[0] - want_px))
        err = np.abs(flt - want_px)
        smooth = inner & (spread.max(axis=2) < 5e-4)
        excess = (err - spread)[inner]
        print(f"{name} light {light}: float max |err| {err[inner].max():.2g}, median "
              f"{np.median(err[inner]):.2g} over {inner.sum()} pixels; smooth ({smooth.sum()}) "
              f"max {err[smooth].max():.2g}; beyond the spread {excess.max():.2g}; "
              f"JS CPU max rel {rel:.2g}")
        assert smooth.sum() > 0.5 * inner.sum()
        assert err[smooth].max() < 1e-3, f"float target off by {err[smooth].max():.2g}"
        assert excess.max() < 5e-4, f"float target off by {excess.max():.2g} beyond the spread"
        err8 = np.abs(u8 - np.round(255 * want_px))[smooth]
        assert err8.max() <= 1, f"8-bit canvas off by {err8.max()} levels (light {light})"
        shown.append(flt)
    assert np.abs(shown[0] - shown[1])[inner].max() > 0.05  # the light moved the pixels
