"""The viewer draws every dense model between the captured directions as
``fitting.tensor.directional`` evaluates them (web/viewer/models/dense.js, CPU and GLSL).

On the quad of ``test_viewer`` (its microfacet material as the truth), a dense capture of
6 views × 6 lights is the truth at every texel's local directions; each model is fitted to
it, rewritten as a directional material (``interpolate``) and published as the fit job
packages it (the model's arrays, ``directional/*`` and ``header.meta.directional``). What
is under test is that the viewer draws that material as ``DirectionalMaterial.predict``
evaluates it, not the fit's fidelity: pca, tucker and cp through their own terms, the
others (cta, kcta, std, whose terms come from the SVD of their reconstruction) drawn by
the same module because their package carries the directional part, whatever the model's
name.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest

from acquisition.jsonable import jsonable
from acquisition.relight import Surface
from acquisition.texels import TexelMap
from fitting.tensor import CP, CTA, KCTA, PCA, STD, Tucker, directional
from service.jobs.context import JobContext
from storage.materials import PACKAGE
from storage.package import read_package, split_model_arrays, write_package
from tests.e2e.test_viewer import _publish, quad_material
from tests.integration.conftest import ADMIN, Deployment
from tests.support.viewer import check_local_values, check_pixels, open_viewer, set_camera

pytestmark = [pytest.mark.browser, pytest.mark.slow]
__all__ = ["quad_material"]  # the fixture, shared with test_viewer

#: small and quick: the fit's fidelity is not under test (cta, kcta: clustered along texels)
MODELS = {"pca": lambda: PCA(rank=3), "tucker": lambda: Tucker(ranks=[4, 4, 8, 3]),
          "cp": lambda: CP(rank=6, max_iter=30),
          "cta": lambda: CTA(n_clusters=2, mode=2, max_iter=3),
          "kcta": lambda: KCTA(n_clusters=3, k=2, mode=2, max_iter=3),
          "std": lambda: STD(max_iter=3)}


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
        header, _ = read_package(c.get(f"/v1/materials/{mid}/package").content)
    # the directional part first, whatever the model (storage/package.py)
    assert [e["name"] for e in header["arrays"]][:2] == ["directional/table",
                                                         "directional/coefficients"]
    assert header["required"] == ["directional/table"]
    open_viewer(page, embedded.base_url + f"/viewer/{mid}#token={ADMIN}")
    assert page.evaluate("window.viewer.atlas.model") == name
    assert page.evaluate("window.viewer.atlas.K") == m.K
    set_camera(page)
    # models/dense.js on the CPU is DirectionalMaterial.predict (local frame; θh = 0 and
    # grazing included)
    rel = check_local_values(page, m, len(texels))
    # as the SSF's (test_viewer): the table is piecewise linear in sqrt(θh), with a cusp at
    # the mirror direction (check_pixels' sub-pixel spread)
    surface: Surface = quad_material["surface"]
    shown, inner = check_pixels(page, surface, m, f"{name} (JS CPU max rel {rel:.2g})")
    assert np.abs(shown[0] - shown[1])[inner].max() > 0.05  # the light moved the pixels


def test_the_viewer_models_are_the_registry_s() -> None:
    """``viewer_models()`` (the materials' ``viewer_url``) is every dense model of the
    registry and the sample models whose modules viewer.js picks by name, nothing else; each
    such module exists."""
    import re
    from pathlib import Path

    from fitting.registry import MODELS as REGISTRY
    from service.schemas import SAMPLE_VIEWERS, viewer_models

    dense = {n for n, e in REGISTRY.items() if e.consumes == "dense"}
    assert {"cta", "kcta", "std", "wtucker", "halrtc", "em-cp"} <= dense
    assert viewer_models() == dense | set(SAMPLE_VIEWERS)
    web = Path(__file__).resolve().parents[2] / "web" / "viewer"
    block = re.search(r"export const MODELS = \{(.*?)\};", (web / "viewer.js").read_text(), re.S)
    assert block is not None
    picked = dict(re.findall(r'(\w+): \(\) => import\("\./models/(\w+)\.js"\)', block.group(1)))
    assert set(picked) == set(SAMPLE_VIEWERS)
    for module in (*picked.values(), "dense"):
        assert (web / "models" / f"{module}.js").is_file()
