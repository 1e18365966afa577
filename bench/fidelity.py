"""The error budget of the capture → material chain, by oracle substitution (issue 11).

    .venv/bin/python bench/fidelity.py                       # all three rigs, CI size
    .venv/bin/python bench/fidelity.py --size medium --rigs dome
    .venv/bin/python bench/fidelity.py --fits ssf microfacet --json bench/out/fidelity.json
    .venv/bin/python bench/fidelity.py --fits ssf ssf-isotropic --no-sfm   # the φh axis' effect
    .venv/bin/python bench/fidelity.py --fits microfacet microfacet-normals microfacet-normals-8 \
        --no-sfm                        # refine_normals (at its default penalty, and at 8)

Captures come from Mitsuba 3 (``tests.support.pbr``: principled BSDF with textured base
colour, roughness and metallic; GGX highlights, a gold-like metal, one indirect bounce,
Monte Carlo noise), rendered once per machine into the PBR cache. The ground truth is
Mitsuba's own ``bsdf.eval``. For every rig kind and fit model the table gives, at each
level of ``tests.support.fidelity`` (capacity → extraction → chain with known poses → chain
with SfM where the rig allows it), the BRDF median relative error at the observed
directions (also per region: matte / glossy / metal), the held-out relighting relative
RMS (median and p90 over held-out images), the fraction of negative BRDF values and the
samples per texel. ``oracle`` is the floor of the relighting path itself: the true mesh
and BSDF relit like a material (Monte Carlo noise, interreflections, pixel filtering);
``atlas oracle`` relights the true BSDF averaged over each texel of the level's atlas: the
best any material at that texel size can do.
Each level's increase over the one above it is what that stage spends.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from acquisition.rig import RigKind, profile  # noqa: E402
from tests.support import fidelity as F  # noqa: E402
from tests.support.pbr import cached_pbr_capture, load_pbr_ground_truth  # noqa: E402

SIZES, FOOTPRINT = F.SIZES, F.FOOTPRINT
REGIONS = ("matte", "glossy", "metal")


def fit_fn(name: str) -> F.FitFn:
    if name == "ssf":
        return F.default_fit()
    if name == "ssf-isotropic":  # the registry's defaults before the φh axis (issue #14)
        return F.default_fit({"anisotropic": False})
    if name == "microfacet":
        from fitting.microfacet import Microfacet

        return lambda train, n: Microfacet().fit(train, n_texels=n)
    if name.startswith("microfacet-slack-"):  # "microfacet-slack-S": roughness_slack S
        from fitting.microfacet import Microfacet

        slack = float(name.split("-")[2])
        return lambda train, n: Microfacet(roughness_slack=slack).fit(train, n_texels=n)
    if name.startswith("microfacet-normals"):  # "microfacet-normals[-PENALTY]"
        from fitting.microfacet import Microfacet

        extra = {"normal_penalty": float(name.split("-")[2])} if name.count("-") == 2 else {}
        return lambda train, n: Microfacet(refine_normals=True, **extra).fit(train, n_texels=n)
    if name == "microfacet+ssf":
        from fitting.microfacet import Microfacet

        return lambda train, n: Microfacet(residual_components=2).fit(train, n_texels=n)
    raise SystemExit(f"unknown fit {name!r}")


def run_rig(rig: str, size: str, fits: list[str], work: Path, sfm: bool) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    manifest = cached_pbr_capture(rig, **SIZES[size][rig])  # type: ignore[arg-type]
    gt = load_pbr_ground_truth(manifest.parent)
    capture = F.load_capture(manifest)
    print(f"[{rig}] capture {manifest.parent} ready in {time.perf_counter() - t0:.1f} s",
          flush=True)

    true = F.true_geometry(gt, capture, F.auto_atlas(gt, capture, FOOTPRINT[size]))
    store_true = F.extract_store(true, manifest, work / f"{rig}-true.zarr")
    images = F.heldout_images(gt, store_true, true.capture, manifest)
    oracle = F.relight_errors(gt, true, images[:8], None)
    rows.append({"rig": rig, "level": "oracle", "fit": "true BSDF",
                 "relight_rel_rms": oracle["rel_rms"],
                 "relight_rel_rms_p90": oracle["rel_rms_p90"]})
    tt = F.texel_truth(gt, true)

    def texel_truth(texel: Any, wi: Any, wo: Any) -> Any:
        return F.true_brdf(gt, tt, texel, wi, wo, average=True) * wi[:, 2:3].clip(0, None)

    atlas = F.relight_errors(gt, true, images[:8], texel_truth)
    rows.append({"rig": rig, "level": "atlas oracle", "fit": "true BSDF per texel",
                 "relight_rel_rms": atlas["rel_rms"], "relight_rel_rms_p90": atlas["rel_rms_p90"]})
    levels: list[tuple[str, F.Geometry, Any, bool]] = [
        ("capacity", true, store_true, True), ("extraction", true, store_true, False)]
    t = time.perf_counter()
    reg = F.registered_geometry(capture, manifest, texel_footprint=FOOTPRINT[size])
    print(f"[{rig}] registration (known poses) {time.perf_counter() - t:.1f} s, "
          f"{len(reg.texels)} texels", flush=True)
    levels.append(("chain known poses", reg, F.extract_store(reg, manifest,
                                                             work / f"{rig}-reg.zarr"), False))
    if sfm and not profile(rig).needs_view_poses:  # SfM finds the poses (coaxial)
        m2 = cached_pbr_capture(rig, poses="unknown", **SIZES[size][rig])  # type: ignore[arg-type]
        cap2 = F.load_capture(m2)
        try:
            t = time.perf_counter()
            g2 = F.registered_geometry(cap2, m2, texel_footprint=FOOTPRINT[size])
            print(f"[{rig}] registration (SfM) {time.perf_counter() - t:.1f} s", flush=True)
            levels.append(("chain SfM", g2, F.extract_store(g2, m2, work / f"{rig}-sfm.zarr"),
                           False))
        except Exception as exc:
            rows.append({"rig": rig, "level": "chain SfM", "fit": "-", "error": str(exc)})
    for name, geom, store, exact in levels:
        for fit in fits:
            t = time.perf_counter()
            r = F.evaluate_level(name, gt, geom, store, manifest if name != "chain SfM" else m2,
                                 fit_fn(fit), exact=exact, off_slice=profile(rig).light_frame == "camera",
                                 max_heldout_images=8, max_texels=1500)
            row = {"rig": rig, "fit": fit, **r.row(), "seconds": time.perf_counter() - t}
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def _pct(x: Any) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.1f} %"


def table(rows: list[dict[str, Any]]) -> str:
    head = ("| rig | level | fit | BRDF median (matte / glossy / metal) | relight rel. RMS "
            "median (p90) | negative | samples/texel | surface, normal |\n"
            "|---|---|---|---|---|---|---|---|")
    out = [head]
    for r in rows:
        if "error" in r:
            out.append(f"| {r['rig']} | {r['level']} | {r['fit']} | failed: {r['error'][:80]} "
                       "| | | | |")
            continue
        reg = r.get("by_region") or {}
        parts = " / ".join(_pct(reg.get(i)) for i in range(len(REGIONS)))
        brdf = f"{_pct(r.get('brdf_median'))} ({parts})" if "brdf_median" in r else "—"
        if "off_slice_median" in r:
            brdf += f"; off the slice {_pct(r['off_slice_median'])}"
        rel = f"{_pct(r['relight_rel_rms'])} ({_pct(r['relight_rel_rms_p90'])})"
        neg = _pct(r.get("negative")) if "negative" in r else "—"
        spt = f"{r['samples_per_texel']:.1f}" if "samples_per_texel" in r else "—"
        geo = (f"{_pct(r['surface_median'])}, {r['normal_deg_median']:.1f}°"
               if "surface_median" in r else "—")
        out.append(f"| {r['rig']} | {r['level']} | {r['fit']} | {brdf} | {rel} | {neg} | {spt} "
                   f"| {geo} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rigs", nargs="+", default=[k.value for k in RigKind])
    ap.add_argument("--size", choices=sorted(SIZES), default="ci")
    ap.add_argument("--fits", nargs="+", default=["ssf"])
    ap.add_argument("--no-sfm", action="store_true", help="skip the coaxial SfM level")
    ap.add_argument("--json", type=Path, help="write the rows here too")
    args = ap.parse_args()
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="matacq-fidelity-") as tmp:
        for rig in args.rigs:
            rows += run_rig(rig, args.size, args.fits, Path(tmp), not args.no_sfm)
    print()
    print(table(rows))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=1, default=str))


if __name__ == "__main__":
    main()
