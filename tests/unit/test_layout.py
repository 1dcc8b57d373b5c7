"""The layout holds (docs/architecture.md "Layout", issue 27): the import contracts of
``pyproject.toml`` (``[tool.importlinter]``: services never import each other, ``shared``
imports no service, the orchestrator's rooms in layers, no circle between sibling packages)
and no circle between two modules anywhere in ``services`` and ``shared``.

The same checks run on a small throw-away tree with a breach of each kind, so a check that
stopped seeing one would fail here too.
"""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import grimp
import pytest
from importlinter.cli import lint_imports

ROOT = Path(__file__).resolve().parents[2]


def circles(*packages: str) -> list[list[str]]:
    """The circles of module imports in ``packages``: each strongly connected set of two or
    more modules (Tarjan's algorithm, iterative), sorted."""
    graph = grimp.build_graph(*packages, cache_dir=None)
    edges = {m: sorted(graph.find_modules_directly_imported_by(m)) for m in graph.modules}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, 0)]
        while work:
            node, i = work.pop()
            if i == 0:
                index[node] = low[node] = len(index)
                stack.append(node)
                on_stack.add(node)
            succ = edges[node]
            if i < len(succ):
                work.append((node, i + 1))
                nxt = succ[i]
                if nxt not in index:
                    work.append((nxt, 0))
                elif nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
                continue
            if low[node] == index[node]:
                comp = []
                while True:
                    m = stack.pop()
                    on_stack.discard(m)
                    comp.append(m)
                    if m == node:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
    return sorted(found)


def test_the_import_contracts_are_kept(capsys):
    code = lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True)
    assert code == 0, capsys.readouterr().out


def test_no_module_imports_itself_round_a_circle():
    assert circles("services", "shared") == []


@pytest.fixture
def probe(tmp_path, monkeypatch):
    """A tree of two packages, ``probe_services`` (``a``, ``b`` services) and
    ``probe_shared``, to write breaches into."""
    def write(files: dict[str, str]) -> Path:
        for name, text in files.items():
            path = tmp_path / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(textwrap.dedent(text))
        return tmp_path

    monkeypatch.syspath_prepend(str(tmp_path))
    yield write
    for name in [m for m in sys.modules if m.startswith("probe_")]:
        del sys.modules[name]


CONTRACTS = """
[importlinter]
root_packages =
    probe_services
    probe_shared

[importlinter:contract:independent]
name = services never import each other
type = independence
modules =
    probe_services.a
    probe_services.b

[importlinter:contract:shared]
name = shared imports no service
type = forbidden
source_modules =
    probe_shared
forbidden_modules =
    probe_services
"""


def _tree(a_imports: str = "", shared_imports: str = "") -> dict[str, str]:
    return {"probe_services/__init__.py": "", "probe_services/a/__init__.py": "",
            "probe_services/a/core.py": a_imports + "\nX = 1\n",
            "probe_services/b/__init__.py": "", "probe_services/b/core.py": "Y = 2\n",
            "probe_shared/__init__.py": "", "probe_shared/util.py": shared_imports + "\nZ = 3\n"}


@pytest.mark.parametrize("tree, kept", [
    (_tree(), True),
    (_tree(a_imports="from probe_services.b.core import Y"), False),
    (_tree(shared_imports="from probe_services.a.core import X"), False),
])
def test_the_contracts_see_a_breach(probe, tree, kept, capsys):
    root = probe(tree | {"contracts.ini": CONTRACTS})
    code = lint_imports(config_filename=str(root / "contracts.ini"), no_cache=True)
    assert (code == 0) is kept, capsys.readouterr().out


def test_the_circle_check_sees_a_circle(probe):
    probe({"probe_services/__init__.py": "",
           "probe_services/p.py": "from probe_services import q\n",
           "probe_services/q.py": "from probe_services import r\n",
           "probe_services/r.py": "import probe_services.p\n",
           "probe_services/s.py": "from probe_services import p\n"})
    assert circles("probe_services") == [["probe_services.p", "probe_services.q",
                                          "probe_services.r"]]
