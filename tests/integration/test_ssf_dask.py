"""The SSF fit mapped over the real two-worker Dask cluster equals a single-process fit."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from fitting.samples import Samples
from fitting.ssf import SSF, split_samples
from service.jobs.dask_map import DaskChunkMapper
from tests.integration.conftest import Deployment
from tests.support.graph_size import TaskSpecSizes, spec_sizes
from tests.unit.fitting.ssf import synthetic as sy

pytestmark = [pytest.mark.slow, pytest.mark.postgres]


@dataclass(frozen=True)
class NpzChunks:
    """Chunks saved as .npz files on the shared file system; handles are their indices."""

    folder: str

    def __call__(self, i: int) -> Samples:
        with np.load(Path(self.folder) / f"chunk-{i}.npz") as z:
            return Samples.from_arrays(z["texel"], z["wi"], z["wo"], z["value"], z["weight"])


def test_two_worker_fit_equals_single_process(scaled: Deployment, tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    scene = sy.make_scene((sy.PLASTIC, sy.METAL, sy.PAINT), 16, 4, rng)
    light, cam = sy.images(rng, 60)
    cap = sy.capture(scene, light, cam, rng, visible=0.9, noise=0.02)
    chunks = split_samples(cap.samples, 2500)
    assert len(chunks) >= 4
    for i, ch in enumerate(chunks):
        np.savez(tmp_path / f"chunk-{i}.npz", texel=ch.texel, wi=ch.wi, wo=ch.wo, value=ch.value,
                 weight=ch.weight)
    params = {"components": 3, "max_iter": 6, "seed": 0, "lambda_spatial": 0.5, "landmarks": 32}
    local = SSF(**params).fit(chunks, n_texels=scene.n_texels)
    mapper = DaskChunkMapper(scaled.services.executor.client, NpzChunks(str(tmp_path)),
                             tmp_path / "spill")
    dist = SSF(**params).fit(list(range(len(chunks))), n_texels=scene.n_texels, map_chunks=mapper)
    assert mapper.passes > 6
    a, b = local.to_arrays(), dist.to_arrays()
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], np.ndarray):
            np.testing.assert_allclose(b[k], a[k], rtol=1e-8, atol=1e-10, err_msg=k)
    idx = np.arange(0, len(cap.samples), 97)
    np.testing.assert_allclose(dist.predict(cap.samples.texel[idx], cap.samples.wi[idx],
                                            cap.samples.wo[idx]),
                               local.predict(cap.samples.texel[idx], cap.samples.wi[idx],
                                             cap.samples.wo[idx]), rtol=1e-8, atol=1e-10)


def test_large_state_never_travels_through_the_scheduler(scaled: Deployment,
                                                         tmp_path: Path) -> None:
    # A state of 5.8 MB (40 000 texels × 3 components, coefficients and their transposed
    # copy) used to be an argument of every task of every pass; now the scheduler holds
    # a few KB per task and the workers read the state from files.
    rng = np.random.default_rng(5)
    scene = sy.make_scene((sy.PLASTIC, sy.METAL), 8, 4, rng)
    light, cam = sy.images(rng, 30)
    cap = sy.capture(scene, light, cam, rng, visible=0.9, noise=0.02)
    chunks = split_samples(cap.samples, 600)
    assert len(chunks) >= 3
    for i, ch in enumerate(chunks):
        np.savez(tmp_path / f"chunk-{i}.npz", texel=ch.texel, wi=ch.wi, wo=ch.wo, value=ch.value,
                 weight=ch.weight)
    n_texels = 40_000  # most of them unseen: the state is large, the samples are few
    params = {"components": 3, "max_iter": 2, "seed": 0}
    client = scaled.services.executor.client
    client.register_plugin(TaskSpecSizes(), name="matacq-task-spec-sizes")
    mapper = DaskChunkMapper(client, NpzChunks(str(tmp_path)), tmp_path / "spill")
    dist = SSF(**params).fit(list(range(len(chunks))), n_texels=n_texels, map_chunks=mapper)
    state_bytes = 2 * dist.state_.coefficients.nbytes
    assert state_bytes > 5_000_000
    sizes = {k: v for k, v in client.run_on_scheduler(spec_sizes).items()
             if k.startswith("_apply-")}
    assert len(sizes) == mapper.passes * len(chunks), (len(sizes), mapper.passes)
    assert max(sizes.values()) < 32_000, sorted(sizes.values())[-3:]  # paths, not arrays
    assert mapper.max_task_bytes < 32_000
    assert not list((tmp_path / "spill").iterdir())  # each pass removed its files
    local = SSF(**params).fit(chunks, n_texels=n_texels)
    np.testing.assert_allclose(dist.state_.coefficients, local.state_.coefficients,
                               rtol=1e-8, atol=1e-10)
