"""Every shared library that the venv's native code needs is installed by the set-up.

On a fresh machine only the base image's packages (``docker/base-image-packages.txt``) and
what ``scripts/setup.sh`` / ``docker/Dockerfile`` install (``scripts/system-packages.txt``)
are there. These tests list the ``NEEDED`` entries of every ELF file in the venv (extension
modules, the libraries wheels ship, executables), drop those the wheel ships itself, map
the rest to their Debian packages with ``dpkg -S`` and fail when a package is in neither
list (nor pulled in by one of them). A second test imports the native stack, as the
service and the tests use it, and checks every system library the process has mapped,
which also covers libraries loaded with ``dlopen``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
import textwrap
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
SETUP_LIST = ROOT / "scripts" / "system-packages.txt"
TEST_LIST = ROOT / "scripts" / "system-packages-test.txt"
BASE_LIST = ROOT / "docker" / "base-image-packages.txt"
SITE = Path(sysconfig.get_paths()["purelib"]).resolve()
VENV = Path(sys.prefix).resolve()

# Modules that are never loaded by matacq and that need libraries no wheel of ours ships:
# Open3D-ML's operators, imported only by `import open3d.ml.torch` / `open3d.ml.tf` with
# PyTorch or TensorFlow (and CUDA) installed.
# numba's TBB threading layer, used only when the `tbb` wheel is installed (numba then takes
# OpenMP, from libgomp1). Keys are path prefixes below site-packages.
OPTIONAL = {
    "open3d/open3d_torch_ops.so": "Open3D-ML for PyTorch (needs libtorch, CUDA)",
    "open3d/open3d_tf_ops.so": "Open3D-ML for TensorFlow (needs libtensorflow_framework)",
    "numba/np/ufunc/tbbpool.": "numba's TBB threading layer (needs the tbb wheel's libtbb)",
}
SYSTEM_DIRS = ["/lib/x86_64-linux-gnu", "/usr/lib/x86_64-linux-gnu", "/lib64", "/usr/lib64",
               "/lib", "/usr/lib", "/usr/local/lib"]

pytestmark = pytest.mark.skipif(not (shutil.which("dpkg-query") and shutil.which("readelf")),
                                reason="needs a Debian machine with binutils (readelf)")


def read_list(path: Path) -> list[str]:
    """Package names of a list file: one a line, `#` starts a comment."""
    names = []
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.append(line.split()[0])
    return names


# --- ELF files and their dynamic sections ----------------------------------------------------

@dataclass
class Elf:
    path: Path
    needed: list[str] = field(default_factory=list)
    search: list[str] = field(default_factory=list)  # RPATH + RUNPATH, $ORIGIN expanded


@dataclass
class Venv:
    elves: list[Elf]
    files: dict[str, set[str]]  # top-level entry of site-packages -> file names below it
    libs: set[str]  # file names in the `*.libs` folders auditwheel fills


def candidates(roots: Iterable[Path]) -> tuple[list[Path], dict[str, set[str]]]:
    """Files that may be ELF (names with `.so`, executables without a suffix), in one walk
    that also records every top-level package's file names."""
    found: list[Path] = []
    files: dict[str, set[str]] = {}
    for root in roots:
        for dirpath, _dirs, names in os.walk(root):
            d = Path(dirpath)
            if root == SITE and d != SITE:
                files.setdefault(d.relative_to(SITE).parts[0], set()).update(names)
            for name in names:
                p = d / name
                if (".so" in name or ("." not in name and os.access(p, os.X_OK))) \
                        and not p.is_symlink():
                    found.append(p)
    return sorted(found), files


def is_elf(p: Path) -> bool:
    try:
        with open(p, "rb") as f:
            return f.read(4) == b"\x7fELF"
    except OSError:
        return False


def read_dynamic(paths: list[Path]) -> list[Elf]:
    """``readelf -d`` of all files, a few hundred per call (about 0.5 s for the venv)."""
    elves: dict[Path, Elf] = {p: Elf(p) for p in paths}
    for i in range(0, len(paths), 400):
        chunk = paths[i:i + 400]
        out = subprocess.run(["readelf", "-d", "-W", *map(str, chunk)], capture_output=True,
                             text=True, check=False).stdout
        current = elves[chunk[0]] if len(chunk) == 1 else None
        for line in out.splitlines():
            m = re.match(r"^File: (.+)$", line)
            if m:
                current = elves.get(Path(m.group(1)))
                continue
            if current is None:
                continue
            m = re.search(r"\((NEEDED|RPATH|RUNPATH)\)\s+\S.*?\[(.*)\]", line)
            if not m:
                continue
            if m.group(1) == "NEEDED":
                current.needed.append(m.group(2))
            else:
                origin = str(current.path.parent)
                for d in m.group(2).split(":"):
                    if d:
                        current.search.append(d.replace("${ORIGIN}", origin)
                                              .replace("$ORIGIN", origin))
    return list(elves.values())


def fingerprint(paths: Iterable[str | Path]) -> str:
    h = hashlib.sha256()
    for p in paths:
        try:
            st = os.stat(p)
            h.update(f"{p} {st.st_size} {st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{p} -\n".encode())
    return h.hexdigest()


def scan_venv(cache: Any) -> Venv:
    """The venv's ELF files with their dynamic sections; the readelf results are kept in
    pytest's cache, keyed by every candidate's path, size and mtime."""
    paths, files = candidates([SITE, VENV / "bin"])
    key = fingerprint(paths)
    hit = cache.get("matacq/system-deps/readelf", None) if cache is not None else None
    if hit and hit.get("key") == key:
        elves = [Elf(Path(p), n, s) for p, n, s in hit["elves"]]
    else:
        elves = read_dynamic([p for p in paths if is_elf(p)])
        if cache is not None:
            cache.set("matacq/system-deps/readelf", {
                "key": key, "elves": [[str(e.path), e.needed, e.search] for e in elves]})
    libs = set().union(*(names for top, names in files.items() if top.endswith(".libs")))
    return Venv(elves, files, libs)


def rpath_names(elf: Elf) -> set[str]:
    """File names in the object's RPATH/RUNPATH folders inside the venv."""
    names: set[str] = set()
    for d in elf.search:
        p = Path(os.path.normpath(d))
        if p.is_dir() and (p == VENV or VENV in p.parents):
            names.update(x.name for x in p.iterdir())
    return names


def top_package(elf: Elf) -> str:
    return elf.path.relative_to(SITE).parts[0] if SITE in elf.path.parents else ""


def optional(rel: str) -> bool:
    return any(rel.startswith(prefix) for prefix in OPTIONAL)


def system_needs(venv: Venv) -> tuple[dict[str, set[str]], dict[str, set[str]]]:
    """{library name: objects needing it} for the libraries no wheel ships, and the same for
    those found nowhere on this machine. A library counts as shipped when the object finds it
    in the venv: through its RPATH/RUNPATH, among its own package's files or those its
    package's other objects reach (Mitsuba's plugins have no RUNPATH: they rely on
    libmitsuba.so, which reaches ../drjit), or in a `*.libs` folder."""
    shipped = {top: set(names) for top, names in venv.files.items()}
    for elf in venv.elves:
        shipped.setdefault(top_package(elf), set()).update(rpath_names(elf))
    system: dict[str, set[str]] = {}
    for elf in venv.elves:
        rel = str(elf.path.relative_to(SITE)) if SITE in elf.path.parents else str(elf.path)
        if optional(rel):
            continue
        own = rpath_names(elf) | shipped.get(top_package(elf), set()) | venv.libs
        for lib in elf.needed:
            if lib not in own:
                system.setdefault(lib, set()).add(rel)
    missing = {lib: who for lib, who in system.items() if system_path(lib) is None}
    return system, missing


@cache
def ldconfig_cache() -> dict[str, str]:
    ldconfig = shutil.which("ldconfig") or "/sbin/ldconfig"
    out = subprocess.run([ldconfig, "-p"], capture_output=True, text=True, check=False).stdout
    found: dict[str, str] = {}
    for line in out.splitlines():
        m = re.match(r"\s+(\S+) \((.*)\) => (\S+)", line)
        if m and "x86-64" in m.group(2):
            found.setdefault(m.group(1), m.group(3))
    return found


def system_path(lib: str) -> str | None:
    """Where the dynamic linker finds ``lib`` outside the venv (cache, then default dirs)."""
    if lib in ldconfig_cache():
        return ldconfig_cache()[lib]
    for d in SYSTEM_DIRS:
        if os.path.exists(os.path.join(d, lib)):
            return os.path.join(d, lib)
    return None


# --- Debian packages ---------------------------------------------------------------------------

def dpkg_owners(paths: Iterable[str]) -> dict[str, set[str]]:
    """{path: packages owning it}; with /usr-merge a file may be recorded under /lib or
    /usr/lib, so each is looked up by ``*/<name>`` and matched on its real file."""
    paths = sorted(set(paths))
    if not paths:
        return {}
    names = sorted({os.path.basename(p) for p in paths})
    out = subprocess.run(["dpkg-query", "-S", *(f"*/{n}" for n in names)], capture_output=True,
                         text=True, check=False).stdout
    by_real: dict[str, set[str]] = {}
    for line in out.splitlines():
        pkgs, _, where = line.partition(": ")
        if not where or "diversion" in pkgs:
            continue
        real = os.path.realpath(where)
        for pkg in pkgs.split(", "):
            by_real.setdefault(real, set()).add(pkg.split(":")[0])
    return {p: by_real.get(os.path.realpath(p), set()) for p in paths}


def owners_cached(paths: Iterable[str], cache: Any) -> dict[str, set[str]]:
    """dpkg_owners, kept in pytest's cache while the files and the dpkg database are the same
    (`dpkg-query -S` reads every package's file list: seconds on a busy machine)."""
    paths = sorted(set(paths))
    key = fingerprint([*paths, "/var/lib/dpkg/status"])
    slot = "matacq/system-deps/dpkg-" + hashlib.sha256("\n".join(paths).encode()).hexdigest()[:16]
    hit = cache.get(slot, None) if cache is not None else None
    if hit and hit.get("key") == key:
        return {p: set(v) for p, v in hit["owners"].items()}
    owners = dpkg_owners(paths)
    if cache is not None:
        cache.set(slot, {"key": key, "owners": {p: sorted(v) for p, v in owners.items()}})
    return owners


@cache
def installed_depends() -> dict[str, list[list[str]]]:
    """Depends + Pre-Depends of every installed package, as lists of alternatives."""
    out = subprocess.run(["dpkg-query", "-W", "-f=${Package}\t${Provides}\t${Pre-Depends}, "
                          "${Depends}\n"], capture_output=True, text=True, check=True).stdout
    deps: dict[str, list[list[str]]] = {}
    provides: dict[str, str] = {}
    for line in out.splitlines():
        pkg, prov, rest = line.split("\t")
        for v in prov.split(","):
            if v.strip():
                provides.setdefault(v.strip().split()[0], pkg)
        deps[pkg] = [[re.sub(r"[\s(:].*", "", a.strip()) for a in clause.split("|")]
                     for clause in rest.split(",") if clause.strip()]
    for pkg, clauses in deps.items():  # virtual names to an installed provider
        deps[pkg] = [[a if a in deps else provides.get(a, a) for a in alts] for alts in clauses]
    return deps


def closure(packages: Iterable[str]) -> set[str]:
    """The packages apt installs for these (installed alternatives of each dependency)."""
    deps = installed_depends()
    seen: set[str] = set()
    stack = list(packages)
    while stack:
        p = stack.pop()
        if p in seen:
            continue
        seen.add(p)
        for alts in deps.get(p, []):
            stack.extend(a for a in alts if a in deps)
    return seen


def allowed_packages() -> set[str]:
    return closure(read_list(SETUP_LIST) + read_list(BASE_LIST))


def verdict(owners: dict[str, set[str]], who: dict[str, set[str]]) -> list[str]:
    allowed = allowed_packages()
    bad = []
    for path, pkgs in sorted(owners.items()):
        if not pkgs:
            bad.append(f"{path} (needed by {', '.join(sorted(who[path])[:3])}) belongs to no "
                       "Debian package: install it through a package listed in "
                       f"{SETUP_LIST.relative_to(ROOT)}")
        elif not pkgs & allowed:
            bad.append(f"{path} from package {' or '.join(sorted(pkgs))} (needed by "
                       f"{', '.join(sorted(who[path])[:3])}) is neither in "
                       f"{SETUP_LIST.relative_to(ROOT)} nor in {BASE_LIST.relative_to(ROOT)}")
    return bad


# --- the tests ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pycache(pytestconfig: pytest.Config) -> Any:
    """pytest's cache (None under `-p no:cacheprovider`)."""
    return getattr(pytestconfig, "cache", None)


def test_lists_are_well_formed() -> None:
    for path in (SETUP_LIST, TEST_LIST, BASE_LIST):
        names = read_list(path)
        assert names, path
        assert len(names) == len(set(names)), f"duplicates in {path}"
        for n in names:
            assert re.fullmatch(r"[a-z0-9][a-z0-9+.-]+", n), (path, n)
    # what setup.sh installs is exactly the list (the Dockerfile reads the same file)
    out = subprocess.run([str(ROOT / "scripts" / "setup.sh"), "--print-system-packages"],
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == read_list(SETUP_LIST)
    out = subprocess.run([str(ROOT / "scripts" / "setup.sh"), "--test",
                          "--print-system-packages"],
                         capture_output=True, text=True, check=True).stdout.split()
    assert out == read_list(SETUP_LIST) + read_list(TEST_LIST)
    dockerfile = (ROOT / "docker" / "Dockerfile").read_text()
    assert "COPY scripts/system-packages.txt" in dockerfile


def test_every_needed_system_library_is_installed_by_the_setup(pycache: Any) -> None:
    system, missing = system_needs(scan_venv(pycache))
    assert "libOpen3D.so.0.20" not in system and "libmitsuba.so" not in system  # shipped
    assert {"libc.so.6", "libEGL.so.1", "libatomic.so.1"} <= set(system)  # seen, not shipped
    assert not missing, (
        "libraries needed by the venv's native modules that this machine does not have "
        "(run scripts/setup.sh; if it is installed, add its package to "
        f"{SETUP_LIST.relative_to(ROOT)}): "
        + "; ".join(f"{lib} <- {', '.join(sorted(who)[:3])}" for lib, who in missing.items()))
    paths = {lib: system_path(lib) for lib in system}
    owners = owners_cached((p for p in paths.values() if p), pycache)
    who: dict[str, set[str]] = {}
    for lib, p in paths.items():
        assert p is not None
        who.setdefault(p, set()).update(system[lib])
    bad = verdict(owners, who)
    assert not bad, "\n".join(bad)
    # and the setup list holds nothing that no module needs
    used = set().union(*owners.values()) | set(read_list(BASE_LIST))
    stale = [p for p in read_list(SETUP_LIST) if p not in used and p not in LOADED_ONLY]
    assert not stale, f"{SETUP_LIST.relative_to(ROOT)} lists packages nothing needs: {stale}"


# Packages of the setup list that no NEEDED entry names, only a dlopen (the import test
# sees them mapped).
LOADED_ONLY: set[str] = set()

IMPORT_STACK = textwrap.dedent("""
    import json, sys
    import numpy as np, scipy.linalg
    scipy.linalg.svd(np.random.default_rng(0).random((8, 8)))
    np.linalg.inv(np.eye(4) * 2)
    import cv2
    cv2.GaussianBlur(np.zeros((8, 8), np.float32), (3, 3), 0)
    import open3d as o3d
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((50, 3))))
    pc.estimate_normals()
    import pycolmap
    pycolmap.Reconstruction()
    import OpenEXR
    import numba
    from numba.np.ufunc import parallel  # load the threading layer without compiling (7 s)
    parallel._launch_threads()
    layer = numba.threading_layer()
    import drjit
    import mitsuba as mi
    mi.set_variant("scalar_rgb")
    scene = mi.load_dict({"type": "scene", "integrator": {"type": "path"},
        "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 4, "height": 4}},
        "shape": {"type": "sphere"}, "light": {"type": "constant"}})
    mi.render(scene, spp=1)
    import psycopg
    assert psycopg.pq.__impl__ == "binary", psycopg.pq.__impl__
    import google_crc32c, uvloop, httptools, pydantic_core, msgpack, zarr, yaml, psutil
    fields = [line.split(None, 5) for line in open("/proc/self/maps")]
    maps = sorted({f[5].strip() for f in fields if len(f) == 6 and ".so" in f[5]})
    print(json.dumps({"threading_layer": layer, "maps": maps}))
""")


def test_the_native_stack_loads_only_listed_system_libraries(pycache: Any) -> None:
    """Import and use what the service and the tests use; every system library the process
    maps (NEEDED or dlopen-ed) comes from an allowed package."""
    # Dr.Jit dlopens a system libLLVM when there is one (for Mitsuba's llvm_* variants); the
    # service and the tests use scalar_rgb, so load the stack as on a machine without it.
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "DRJIT_LIBLLVM_PATH": "/nonexistent"}
    out = subprocess.run([sys.executable, "-c", IMPORT_STACK], capture_output=True, text=True,
                         timeout=240, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    base = Path(sys.base_prefix).resolve()
    system = [p for p in report["maps"]
              if not any(Path(p).resolve().is_relative_to(d) for d in (SITE, VENV, base))]
    assert any("libEGL.so" in p for p in system), system  # Open3D's, from the system
    owners = owners_cached(system, pycache)
    bad = verdict(owners, {p: {"the import of the native stack"} for p in system})
    assert not bad, "\n".join(bad)
    assert report["threading_layer"] in {"omp", "tbb", "workqueue"}
