"""The layout's rules, read from the source with `ast` (every import, those inside functions too):
no import cycle, no arrow against the stage order, no private name across modules, no script
loaded by path, and a reason beside every import inside a function.

The stage order (README, "Layout"): app -> serve -> clinical -> evaluate -> infer -> models -> data ->
geometry -> the leaves (xla, viz, metrics, exported, devices) -> smpl / data_synth; train sits beside infer (it
may read infer's run and bundle formats) and only app imports it. The aliases the README
documents (patient_jax.isocenter, .datasets, .training, .cli) may import anything and are
imported by nothing in the package.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("patient_jax", "smpl", "data_synth")
LEAVES = {"xla", "viz", "metrics", "exported", "devices", "version"}
ALIASES = {"patient_jax.isocenter", "patient_jax.datasets", "patient_jax.training", "patient_jax.cli",
           "patient_jax.fitting", "patient_jax.__main__"}
# stage -> the stages it may import (besides itself, the leaves, smpl and data_synth)
ALLOWED = {
    "geometry": set(),
    "data": {"geometry"},
    "models": {"data", "geometry"},
    "infer": {"models", "data", "geometry"},
    "train": {"infer", "models", "data", "geometry"},
    "evaluate": {"infer", "models", "data", "geometry"},
    "clinical": {"evaluate", "infer", "models", "data", "geometry"},
    "serve": {"clinical", "evaluate", "infer", "models", "data", "geometry"},
    "app": {"serve", "clinical", "evaluate", "train", "infer", "models", "data", "geometry"},
}
LOADERS = ("spec_from_file_location", "run_path", "SourceFileLoader", "load_source")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def source_files(roots=PACKAGES) -> dict[str, Path]:
    return {module_name(p): p for r in roots for p in sorted((ROOT / r).rglob("*.py"))}


def imports(tree: ast.Module, name: str, is_package: bool, modules: set) -> list[tuple[str, list[str], int, bool]]:
    """`(target module, imported names, line, inside a function)` for every import of an
    internal module; `from a import b` targets the module `a.b` when there is one."""
    out = []
    base = name if is_package else name.rpartition(".")[0]

    def visit(node, in_fn):
        for child in ast.iter_child_nodes(node):
            fn = in_fn or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                for a in child.names:
                    if a.name.split(".")[0] in PACKAGES:
                        out.append((a.name, [], child.lineno, in_fn))
            elif isinstance(child, ast.ImportFrom):
                mod = child.module or ""
                if child.level:
                    pkg = base.split(".")[: len(base.split(".")) - child.level + 1]
                    mod = ".".join(pkg + ([mod] if mod else []))
                if mod.split(".")[0] in PACKAGES:
                    for a in child.names:
                        sub = f"{mod}.{a.name}"
                        if sub in modules:
                            out.append((sub, [], child.lineno, in_fn))
                        else:
                            out.append((mod, [a.name], child.lineno, in_fn))
            visit(child, fn)

    visit(tree, False)
    return out


def stage(mod: str) -> str:
    parts = mod.split(".")
    if parts[0] not in PACKAGES:
        return "outside"  # experiments/ and tests/: they may import anything
    if parts[0] != "patient_jax":
        return parts[0]  # smpl, data_synth
    if mod in ALIASES:
        return "alias"
    if len(parts) == 1:
        return "root"
    return "leaf" if parts[1] in LEAVES else parts[1]


def arrow_ok(src: str, dst: str) -> bool:
    a, b = stage(src), stage(dst)
    if a == "outside" or a == "alias":
        return True
    if a in ("smpl", "data_synth"):  # the bottom: smpl imports itself only, data_synth smpl too
        return b == a or (a, b) == ("data_synth", "smpl")
    if b in ("smpl", "data_synth"):
        return True
    if b in ("alias", "root"):
        return False
    if a == "root":
        return b == "infer" or dst in ("patient_jax.exported", "patient_jax.xla", "patient_jax.version")  # the lazy public API
    if a == "leaf":
        return False  # the leaves import no other part of the package
    return b == "leaf" or a == b or b in ALLOWED[a]


def find_cycles(graph: dict[str, set]) -> list[list[str]]:
    """The strongly connected components with more than one module (or a self-loop), by Tarjan."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]

    def strong(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def analyse(files: dict[str, Path]) -> dict:
    modules = set(files)
    graph, wrong, private, loaders, unexplained = {}, [], [], [], []
    for name, path in files.items():
        text = path.read_text()
        tree = ast.parse(text)
        lines = text.splitlines()
        edges = imports(tree, name, path.name == "__init__.py", modules)
        graph[name] = {t for t, _, _, _ in edges if t in modules and t != name}
        for target, names, line, in_fn in edges:
            if target in modules and target != name and not arrow_ok(name, target):
                wrong.append(f"{name}:{line} -> {target}")
            private += [f"{name}:{line} imports {target}.{n}" for n in names
                        if n.startswith("_") and not n.startswith("__")]
            if in_fn and name.startswith("patient_jax"):
                near = lines[max(0, line - 4):line]
                if not any("#" in x for x in near):
                    unexplained.append(f"{name}:{line}")
        bound = {}  # names bound to internal modules: their private attributes count too
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                bound.update({(a.asname or a.name.split(".")[0]): a.name for a in node.names
                              if a.name.split(".")[0] in PACKAGES})
            elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] in PACKAGES:
                bound.update({(a.asname or a.name): f"{node.module}.{a.name}" for a in node.names
                              if f"{node.module}.{a.name}" in modules})
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in bound
                    and node.attr.startswith("_") and not node.attr.startswith("__")
                    and bound[node.value.id] != name):
                private.append(f"{name}:{node.lineno} uses {bound[node.value.id]}.{node.attr}")
            if isinstance(node, ast.Call):
                f = node.func
                attr = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
                if attr in LOADERS:
                    loaders.append(f"{name}:{node.lineno} {attr}")
                if (isinstance(f, ast.Attribute) and f.attr in ("insert", "append") and isinstance(f.value, ast.Attribute)
                        and f.value.attr == "path" and getattr(f.value.value, "id", "") == "sys"):
                    loaders.append(f"{name}:{node.lineno} sys.path.{f.attr}")
    return {"graph": graph, "wrong": wrong, "private": private, "loaders": loaders, "unexplained": unexplained,
            "cycles": find_cycles(graph)}


@pytest.fixture(scope="module")
def tree():
    files = source_files()
    files.update({module_name(p): p for d in ("experiments", "tests") for p in sorted((ROOT / d).rglob("*.py"))
                  if p.name != "test_layout.py"})
    return analyse(files)


def test_no_import_cycle(tree):
    assert tree["cycles"] == []


def test_every_arrow_points_down_the_pipeline(tree):
    assert tree["wrong"] == []


def test_no_private_name_across_modules(tree):
    assert [p for p in tree["private"] if not p.startswith("tests.")] == []


def test_no_script_loaded_by_path(tree):
    assert tree["loaders"] == []


def test_every_import_inside_a_function_says_why(tree):
    assert tree["unexplained"] == []


def test_the_stages_are_the_folders(tree):
    stages = {stage(m) for m in tree["graph"] if m.startswith("patient_jax")}
    assert stages == {"root", "leaf", "alias", *ALLOWED}


def test_no_submodule_is_named_after_a_name_its_package_re_exports():
    # `patient_jax.predict` is the function; a submodule of that name would shadow it (or it the module)
    clashes = []
    for init in sorted((ROOT / "patient_jax").rglob("__init__.py")):
        tree = ast.parse(init.read_text())
        exported = set()
        for node in tree.body:
            if isinstance(node, ast.Assign) and any(getattr(t, "id", "") == "__all__" for t in node.targets):
                exported |= {e.value for e in node.value.elts}
        subs = {p.stem for p in init.parent.glob("*.py")} | {p.name for p in init.parent.iterdir()
                                                               if (p / "__init__.py").is_file()}
        clashes += [f"{module_name(init)}.{n}" for n in sorted(exported & subs)]
    assert clashes == []


def test_the_checks_catch_what_they_are_for():
    # a cycle of three, a self-loop, and an acyclic graph
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert find_cycles({"a": {"a"}}) == [["a"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []
    # arrows against the order, and into the aliases
    assert not arrow_ok("patient_jax.infer.pipeline", "patient_jax.evaluate.meshes")
    assert not arrow_ok("patient_jax.data.pipeline", "patient_jax.models.simsiam")
    assert not arrow_ok("patient_jax.evaluate.paper", "patient_jax.train.loop")
    assert not arrow_ok("patient_jax.metrics", "patient_jax.geometry.table")
    assert not arrow_ok("patient_jax.infer.fitting", "patient_jax.isocenter")
    assert not arrow_ok("data_synth.slp", "patient_jax.data.readers")
    assert arrow_ok("patient_jax.app.cli", "patient_jax.train.experiment")
    assert arrow_ok("patient_jax.train.loop", "patient_jax.infer.runs")
    # a private import and a script loaded by path, in source made here
    src = {"patient_jax.infer.x": "from patient_jax.geometry.table import _fit_plane\n",
           "patient_jax.infer.y": "import importlib.util\nimportlib.util.spec_from_file_location('m', 'e.py')\n",
           "patient_jax.infer.z": "def f():\n    from patient_jax.geometry import table\n"}
    res = _analyse_texts(src)
    assert res["private"] == ["patient_jax.infer.x:1 imports patient_jax.geometry.table._fit_plane"]
    assert res["loaders"] == ["patient_jax.infer.y:2 spec_from_file_location"]
    assert res["unexplained"] == ["patient_jax.infer.z:2"]


def _analyse_texts(src: dict, tmp=None) -> dict:
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        files = {}
        for name, text in src.items():
            p = Path(d) / (name.replace(".", "_") + ".py")
            p.write_text(text)
            files[name] = p
        files["patient_jax.geometry.table"] = ROOT / "patient_jax" / "geometry" / "table.py"
        files["patient_jax.geometry"] = ROOT / "patient_jax" / "geometry" / "__init__.py"
        return analyse(files)
