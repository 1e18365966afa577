"""Where the database is used in service/, read from the code (``ast``):

* an ``async def`` in ``service/routes`` (or in the helpers they await) calls nothing that reaches the database: no
  ``<x>.session()``, no function of a ``storage`` module, and no function of its own module
  or of ``service.captures``/``uploads``/``archive``/``services`` that does (transitively);
  such work is *passed* to a thread (``asyncio.to_thread(fn, …)``, ``run_heavy(fn, …)``),
  which is not a call;
* SQL is built only in ``storage/``: no module of ``service/`` imports ``sqlalchemy`` or
  runs ``.execute``/``.scalar``/``.scalars``/``.query``. The exceptions, each for a type:
  ``sqlalchemy.orm.Session`` (the annotation of a dependency or of a helper's session
  argument) and ``sqlalchemy.exc`` in ``service/errors.py`` (it maps the database's refusals
  to answers).

The behavioural side, ``/healthz`` answering while such a handler waits on the database,
is ``tests/integration/test_async_handlers.py``."""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
SERVICE = ROOT / "service"
#: the service modules whose functions a route calls, besides its own
HELPERS = {"captures": "service/captures.py", "uploads": "service/uploads.py",
           "archive": "service/archive.py"}
SQL_METHODS = {"execute", "scalar", "scalars", "query"}
ALLOWED_SQLALCHEMY = {("sqlalchemy.orm", "Session"): None,
                      ("sqlalchemy.exc", "DBAPIError"): "service/errors.py"}


def _calls(fn: ast.AST) -> Iterator[ast.Call]:
    """The calls made by ``fn`` itself: not those in nested sync functions or lambdas
    (those run where they are passed, e.g. in a thread); nested ``async def`` are its own."""
    todo = list(ast.iter_child_nodes(fn))
    while todo:
        node = todo.pop()
        if isinstance(node, ast.FunctionDef | ast.Lambda):
            continue
        if isinstance(node, ast.Call):
            yield node
        todo.extend(ast.iter_child_nodes(node))


def _storage_aliases(tree: ast.Module) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "storage":
            names.update(a.asname or a.name for a in node.names if a.name != "blobs")
    return names


class _Module:
    """One module's functions and which of them reach the database."""

    def __init__(self, path: Path) -> None:
        self.tree = ast.parse(path.read_text(), str(path))
        self.storage = _storage_aliases(self.tree)
        self.funcs: dict[str, ast.FunctionDef | ast.AsyncFunctionDef] = {}
        for node in self.tree.body:
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                self.funcs[node.name] = node
            elif isinstance(node, ast.ClassDef):  # methods, by their bare name
                for item in node.body:
                    if isinstance(item, ast.FunctionDef):
                        self.funcs.setdefault(item.name, item)
        self.db: set[str] = set()


def _direct_db(call: ast.Call, mod: _Module) -> bool:
    f = call.func
    if isinstance(f, ast.Attribute):
        if f.attr in ("session", "new_session") or f.attr in SQL_METHODS:
            return True
        if isinstance(f.value, ast.Name) and f.value.id in mod.storage:
            return True
    return False


def _reaches(call: ast.Call, mod: _Module, helpers: dict[str, _Module]) -> str | None:
    """What DB-reaching function ``call`` calls, or None."""
    f = call.func
    if _direct_db(call, mod):
        return ast.unparse(f)
    if isinstance(f, ast.Name) and f.id in mod.db:
        return f.id
    if isinstance(f, ast.Attribute):
        if isinstance(f.value, ast.Name) and f.value.id in helpers and f.attr in helpers[f.value.id].db:
            return ast.unparse(f)
        # services.submit(...), services.health(...), services.collect_garbage(...)
        if ast.unparse(f.value) in ("services", "self.services") and f.attr in helpers["services"].db:
            return ast.unparse(f)
    return None


def _mark_db(mods: dict[str, _Module], helpers: dict[str, _Module]) -> None:
    """Fixpoint over all modules: a sync function reaches the DB if one of its calls does."""
    changed = True
    while changed:
        changed = False
        for mod in mods.values():
            for name, fn in mod.funcs.items():
                if name in mod.db or isinstance(fn, ast.AsyncFunctionDef):
                    continue
                if any(_reaches(c, mod, helpers) for c in ast.walk(fn) if isinstance(c, ast.Call)):
                    mod.db.add(name)
                    changed = True


def _load() -> tuple[dict[str, _Module], dict[str, _Module]]:
    helpers = {k: _Module(ROOT / v) for k, v in HELPERS.items()}
    helpers["services"] = _Module(SERVICE / "services.py")
    routes = {p.name: _Module(p) for p in sorted((SERVICE / "routes").glob("*.py"))}
    _mark_db({**helpers, **{f"routes/{k}": m for k, m in routes.items()}}, helpers)
    return routes, helpers


def test_the_analysis_sees_database_work() -> None:
    """The rule below can fail: it finds the helpers that do reach the database."""
    routes, helpers = _load()
    assert {"finish_file", "commit", "create_capture", "queue_fit"} <= helpers["captures"].db
    assert {"resume_offset", "_lookup"} <= helpers["uploads"].db
    assert "patch" not in helpers["uploads"].db  # async: it passes its lookups to threads
    assert "submit" in helpers["services"].db
    assert "_latest" in routes["pipeline.py"].db
    assert "part_path" not in helpers["uploads"].db  # a path, no query


def test_no_async_route_handler_calls_the_database_on_the_event_loop() -> None:
    """Nor an ``async def`` of the helpers they await (``uploads.patch``, ``TarStream``)."""
    routes, helpers = _load()
    found = []
    for name, mod in {**routes, **{f"../{HELPERS[k].split('/')[-1]}": m
                                   for k, m in helpers.items() if k in HELPERS}}.items():
        for node in ast.walk(mod.tree):
            if isinstance(node, ast.AsyncFunctionDef):
                for call in _calls(node):
                    what = _reaches(call, mod, helpers)
                    if what is not None:
                        found.append(f"routes/{name}:{call.lineno} {node.name} calls {what}")
    assert not found, "database work on the event loop (pass it to a thread):\n" + "\n".join(found)


def test_sql_is_built_only_in_storage() -> None:
    found = []
    for path in sorted(SERVICE.rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for node in ast.walk(ast.parse(path.read_text(), rel)):
            if isinstance(node, ast.Import):
                found += [f"{rel}:{node.lineno} import {a.name}" for a in node.names
                          if a.name.split(".")[0] == "sqlalchemy"]
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "sqlalchemy":
                for a in node.names:
                    key = (node.module, a.name)
                    if key not in ALLOWED_SQLALCHEMY or ALLOWED_SQLALCHEMY[key] not in (None, rel):
                        found.append(f"{rel}:{node.lineno} from {node.module} import {a.name}")
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                  and node.func.attr in SQL_METHODS):
                found.append(f"{rel}:{node.lineno} .{node.func.attr}(…)")
    assert not found, "SQL outside storage/ (add a named function there):\n" + "\n".join(found)
