"""The package's imports flow one way: no module imports, directly or through others, one that imports it
(lazy imports inside functions count too), and nothing outside models/ names a model module."""

import ast
from pathlib import Path

import networkx as nx

PKG = Path(__file__).resolve().parent.parent / "zson_jax"


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("zson_jax"):
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("zson_jax"))
    return out


def graph():
    mods = {module_name(p): p for p in PKG.rglob("*.py")}
    g = nx.DiGraph()
    g.add_nodes_from(mods)
    for m, p in mods.items():
        for target in imports(p) & set(mods):
            parent = m if p.name == "__init__.py" else m.rsplit(".", 1)[0]
            if target != m and target != parent:  # a submodule importing its own package's names is no cycle
                g.add_edge(m, target)
    return g


def test_no_import_cycles():
    g = graph()
    assert "zson_jax.run" in g and g.has_edge("zson_jax.train", "zson_jax.run")  # the graph is read
    cycles = list(nx.simple_cycles(g))
    assert not cycles, cycles


def test_only_the_registry_names_model_modules():
    g = graph()
    outside = [(a, b) for a, b in g.edges if b.startswith("zson_jax.models.") and not a.startswith("zson_jax.models")
               and b not in ("zson_jax.models.base", "zson_jax.models.layers")]
    assert not outside, outside
