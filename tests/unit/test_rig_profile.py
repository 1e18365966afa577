"""The rig kind's rules live in one place, ``acquisition/rig.py``: every kind has a profile
and a synthetic scene, no other module compares kind names, and the manifest checks and the
service's fit check follow the profile's attributes (a profile changed here changes them)."""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path
from typing import Any

import pytest

from acquisition import rig as rigs
from acquisition.manifest import CaptureManifest, manifest_problems, resolve
from acquisition.rig import PROFILES, RigKind, RigProfile, profile, rig_kind
from acquisition.synthetic import SCENES
from service.captures import fit_rig_problem

ROOT = Path(__file__).resolve().parents[2]
#: The review's check, as written: quoted kind names in the code.
KIND_LITERAL = re.compile(r'"coaxial"|"planar"|"dome"')


def _sources(*packages: str) -> list[Path]:
    return sorted(p for pkg in packages for p in (ROOT / pkg).rglob("*.py"))


def test_every_kind_has_one_profile_and_one_synthetic_scene() -> None:
    assert list(PROFILES) == list(RigKind) and list(SCENES) == list(RigKind)
    assert all(p.kind is k for k, p in PROFILES.items())
    assert [k.value for k in RigKind] == ["dome", "coaxial", "planar"]  # the wire names


def test_only_the_rig_profiles_spell_kind_names() -> None:
    """``grep -rn '"coaxial"\\|"planar"\\|"dome"' acquisition service --include=*.py`` finds
    only ``acquisition/rig.py``; the synthetic scenes are keyed by ``RigKind`` members."""
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
            for p in _sources("acquisition", "service")
            for i, line in enumerate(p.read_text().splitlines(), 1) if KIND_LITERAL.search(line)]
    assert hits and all(h.startswith("acquisition/rig.py:") for h in hits), "\n".join(hits)


def _kind_operand(node: ast.expr) -> bool:
    """``"dome"``, ``RigKind.DOME`` or a tuple/list/set holding one."""
    if isinstance(node, ast.Constant):
        return node.value in {k.value for k in RigKind}
    if isinstance(node, ast.Attribute):
        return isinstance(node.value, ast.Name) and node.value.id == "RigKind"
    if isinstance(node, ast.Tuple | ast.List | ast.Set):
        return any(_kind_operand(e) for e in node.elts)
    return False


def test_no_code_compares_rig_kinds() -> None:
    """No ``kind == "coaxial"``, ``rig != RigKind.COAXIAL`` or ``kind in ("dome", ...)``
    anywhere in the project's code or the test renderers: decisions are profile attributes."""
    found = []
    for p in _sources("acquisition", "service", "fitting", "storage", "tests/support"):
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Compare) and any(
                    _kind_operand(x) for x in (node.left, *node.comparators)):
                found.append(f"{p.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
            if isinstance(node, ast.match_case) and _kind_operand(
                    getattr(node.pattern, "value", ast.Constant(None))):
                found.append(f"{p.relative_to(ROOT)}:{node.pattern.lineno}: case")
    assert found == []


def test_profiles_are_consistent() -> None:
    for p in PROFILES.values():
        if p.fixed_directions:  # a dense tensor needs every view and light fixed in the rig
            assert p.light_frame == "rig" and p.needs_view_poses
        if not p.needs_view_poses:  # poses from SfM: nothing else gives metric scale
            assert p.needs_scale_reference
    with pytest.raises(ValueError, match="fixed directions"):
        RigProfile(RigKind.COAXIAL, light_frame="camera", needs_view_poses=False,
                   fixed_directions=True, default_geometry="hull", needs_scale_reference=True)


def test_lookup_by_member_or_name() -> None:
    assert profile("planar") is profile(RigKind.PLANAR) is PROFILES[RigKind.PLANAR]
    assert rig_kind("coaxial") is RigKind.COAXIAL
    with pytest.raises(ValueError, match=r"unknown rig kind 'turntable' \(dome, coaxial, planar\)"):
        profile("turntable")
    assert rigs.names() == "dome, coaxial or planar"
    assert rigs.names(rigs.kinds_where(lambda p: p.fixed_directions)) == "dome or planar"


def test_manifest_schema_keeps_the_wire_names() -> None:
    schema = CaptureManifest.model_json_schema()
    assert schema["$defs"]["RigKind"]["enum"] == ["dome", "coaxial", "planar"]
    m = _manifest("dome")
    assert m.rig.kind is RigKind.DOME and m.model_dump(mode="json")["rig"]["kind"] == "dome"
    assert resolve(m).profile is PROFILES[RigKind.DOME]
    with pytest.raises(ValueError, match="rig.kind"):
        CaptureManifest.model_validate({**m.model_dump(mode="json"), "rig": {"kind": "turntable"}})


# ---------------------------------------------------------------- decisions follow the profile


def _manifest(kind: str, *, poses: bool = True, offsets: bool = False) -> CaptureManifest:
    view: dict[str, Any] = {"id": "v0", "sensor": "cam", "pose": "unknown"}
    if poses:
        view |= {"pose": "known", "cam_from_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 1]]}
    light: dict[str, Any] = {"id": "l0", "intensity": [1.0, 1.0, 1.0]}
    light |= {"offset": [0.0, -0.03, 0.0]} if offsets else {"position": [0.0, 0.0, 1.0]}
    sha = "0" * 64
    return CaptureManifest.model_validate({
        "format_version": "1.0", "rig": {"kind": kind},
        "sensors": [{"id": "cam", "model": "PINHOLE", "width": 8, "height": 8,
                     "params": [8.0, 8.0, 4.0, 4.0]}],
        "views": [view], "lights": [light],
        "files": [{"path": "a.exr", "size": 1, "sha256": sha}],
        "images": [{"file": "a.exr", "view": "v0", "light": "l0"}]})


def _fields(m: CaptureManifest) -> list[str]:
    return sorted(p.field for p in manifest_problems(m))


@pytest.fixture
def swap(monkeypatch: pytest.MonkeyPatch) -> Any:
    """Replace attributes of one kind's profile for the test."""
    def apply(kind: RigKind, **changes: Any) -> None:
        monkeypatch.setitem(PROFILES, kind, dataclasses.replace(PROFILES[kind], **changes))
    return apply


def test_manifest_checks_ask_the_profile(swap: Any) -> None:
    assert _fields(_manifest("dome")) == []
    assert _fields(_manifest("coaxial", poses=False, offsets=True)) == ["scale_reference"]
    assert _fields(_manifest("dome", poses=False)) == ["views[0].cam_from_world"]
    assert _fields(_manifest("dome", offsets=True)) == ["lights[0].offset", "lights[0].position"]

    swap(RigKind.DOME, needs_view_poses=False, needs_scale_reference=True, fixed_directions=False)
    assert _fields(_manifest("dome", poses=False)) == ["scale_reference"]
    swap(RigKind.DOME, light_frame="camera")
    assert _fields(_manifest("dome", poses=False, offsets=True)) == ["scale_reference"]
    swap(RigKind.COAXIAL, needs_scale_reference=False)
    assert _fields(_manifest("coaxial", poses=False, offsets=True)) == []
    swap(RigKind.COAXIAL, needs_view_poses=True)
    assert _fields(_manifest("coaxial", poses=False, offsets=True)) == ["views[0].cam_from_world"]


def test_offset_message_names_the_kinds_whose_lights_move() -> None:
    [p] = [p for p in manifest_problems(_manifest("planar", offsets=True))
           if p.field == "lights[0].offset"]
    assert p.reason == "offset is only for coaxial rigs; this rig is planar"


def test_dense_models_need_fixed_directions(swap: Any) -> None:
    assert fit_rig_problem("tucker", "dome") is None
    assert fit_rig_problem("ssf", "coaxial") is None and fit_rig_problem("microfacet", "coaxial") is None
    why = fit_rig_problem("tucker", "coaxial")
    assert why is not None and "dense tensor" in why and "(dome or planar)" in why
    swap(RigKind.COAXIAL, fixed_directions=True, light_frame="rig", needs_view_poses=True)
    assert fit_rig_problem("tucker", "coaxial") is None
    swap(RigKind.DOME, fixed_directions=False)
    assert fit_rig_problem("pca", "dome") is not None


def test_default_fits_follow_the_profile(swap: Any) -> None:
    """A commit without ``fits`` queues a compression model of the dense tensor exactly
    where the rig's profile says it has one; the models of the samples everywhere."""
    from service.schemas import CommitOptions

    def models(kind: RigKind, body: dict[str, Any] | None = None) -> list[str]:
        opts = CommitOptions.model_validate(body or {})
        return [f.model for f in opts.fit_requests(profile(kind))]

    assert models(RigKind.DOME) == models(RigKind.PLANAR) == ["microfacet", "ssf", "pca"]
    assert models(RigKind.COAXIAL) == ["microfacet", "ssf"]
    swap(RigKind.DOME, fixed_directions=False)
    assert models(RigKind.DOME) == ["microfacet", "ssf"]
    assert models(RigKind.PLANAR, {"fits": []}) == []
    assert models(RigKind.PLANAR, {"stages": ["validate"]}) == []
    assert models(RigKind.COAXIAL, {"fits": [{"model": "ssf"}]}) == ["ssf"]


def test_a_flat_synthetic_object_is_where_registration_meshes_a_plane() -> None:
    for kind, scene in SCENES.items():
        assert (scene.object == "swatch") == (profile(kind).default_geometry == "plane")
