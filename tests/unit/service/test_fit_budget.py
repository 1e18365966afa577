"""The limits a fit is checked against before queueing (``service/fit_budget.py``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from service import fit_budget
from service.errors import ProblemError
from service.jobs.resources import dense_fit
from service.services import Services
from service.settings import Settings

SHAPE = fit_budget.TensorShape((8, 8, 695_000, 3), "the issue's dome")


def services(tmp_path: Path, **kw: Any) -> Services:
    return Services(settings=Settings(data_dir=tmp_path, **kw), db=None, blobs=None)  # type: ignore[arg-type]


def test_memory_limit_defaults_to_what_admission_allows(tmp_path: Path) -> None:
    limit, why = fit_budget.memory_limit(services(tmp_path, dask_memory_limit="10GiB"))
    assert limit == int(0.8 * 10 * (1 << 30)) and "MATACQ_ADMISSION_MEMORY_FRACTION" in why
    limit, why = fit_budget.memory_limit(services(tmp_path, fit_max_memory_bytes=12345))
    assert (limit, why) == (12345, "MATACQ_FIT_MAX_MEMORY_BYTES")


def test_full_rank_tucker_is_refused_with_its_estimate(tmp_path: Path) -> None:
    svc = services(tmp_path, dask_memory_limit="32GiB")  # the default needs 14.7 GiB
    with pytest.raises(ProblemError) as e:
        fit_budget.check(svc, "tucker", {"ratio": None}, SHAPE)
    assert e.value.status == 422
    reasons = [p["reason"] for p in e.value.problems]
    memory = dense_fit("tucker", {"ratio": None}, SHAPE.shape)[0].memory
    assert f"estimated {memory} bytes" in reasons[0] and memory > 3 << 40
    assert f"limit of {int(0.8 * 32 * (1 << 30))} bytes" in reasons[0]
    assert "MATACQ_FIT_MAX_PACKAGE_BYTES" in reasons[1]  # np.eye(texels) is in the package too
    fit_budget.check(svc, "tucker", {}, SHAPE)  # the default budget fits
    fit_budget.check(svc, "ssf", {}, SHAPE)  # a model of the samples: not checked here


def test_package_limit_alone(tmp_path: Path) -> None:
    svc = services(tmp_path, dask_memory_limit="1TiB", fit_max_package_bytes=1 << 20)
    with pytest.raises(ProblemError) as e:
        fit_budget.check(svc, "pca", {}, SHAPE)
    assert len(e.value.problems) == 1 and "package" in e.value.problems[0]["reason"]


def test_commit_shape_needs_an_explicit_atlas() -> None:
    manifest = {"images": [{"view": f"v{v}", "light": f"l{li}"} for v in range(3)
                           for li in range(4)]}
    assert fit_budget.commit_shape(manifest, None, {}) is None  # automatic atlas: unknown
    where = fit_budget.commit_shape(manifest, None, {"atlas_resolution": 256})
    assert where is not None and where.shape == (3, 4, 65536, 3)
