"""The house: LeRobot's policy layout and naming, and no import cycles between our modules."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import lerobot_class

PACKAGE = Path(lerobot_class.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _top_level_imports(path: Path) -> set[str]:
    """lerobot_class modules imported when `path` is imported (module level, TYPE_CHECKING blocks excluded);
    importing `a.b.c` also runs the packages `a.b` and `a`."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(body: list[ast.stmt]) -> None:
        for node in body:
            if isinstance(node, ast.If) and not _is_type_checking(node):
                visit(node.body)
                visit(node.orelse)
            elif isinstance(node, ast.Try):
                visit(node.body)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[: len(package.split(".")) - node.level + 1]
                    target = ".".join([*base, node.module] if node.module else base)
                else:
                    target = node.module or ""
                found.add(target)
                found.update(f"{target}.{a.name}" for a in node.names)  # `from pkg import submodule`

    visit(ast.parse(path.read_text()).body)
    modules = {_module_name(p) for p in PACKAGE.rglob("*.py")}
    closed = set()
    for target in found:
        parts = target.split(".")
        closed.update(".".join(parts[:k]) for k in range(1, len(parts) + 1))
    return {m for m in closed if m in modules and m != name}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    cycles, state, stack = [], {}, []

    def walk(node: str) -> None:
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                cycles.append([*stack[stack.index(nxt) :], nxt])
            elif nxt not in state:
                walk(nxt)
        stack.pop()
        state[node] = "done"

    for node in sorted(graph):
        if node not in state:
            walk(node)
    return cycles


def test_no_import_cycles():
    graph = {_module_name(p): _top_level_imports(p) for p in PACKAGE.rglob("*.py")}
    graph = {
        k: {m for m in v if not k.startswith(m + ".") and m != "lerobot_class"} for k, v in graph.items()
    }
    assert graph["lerobot_class.demos.tasks"] >= {"lerobot_class.demos.fetch_expert"}  # the graph is read
    assert _cycles(graph) == []


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_policies_follow_lerobots_layout_and_factory_naming():
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    for name in ("class_knn", "class_diffusion"):
        folder = PACKAGE / "policies" / name
        for kind in ("configuration", "modeling", "processor"):
            assert (folder / f"{kind}_{name}.py").is_file(), (name, kind)
        policy_cls = get_policy_class(name)
        assert policy_cls.__module__ == f"lerobot_class.policies.{name}.modeling_{name}"
        assert policy_cls.name == name
        config = policy_cls.config_class()
        assert config.type == name
        pre, post = make_pre_post_processors(config, dataset_stats=None)
        assert pre.steps and post.steps


def test_the_plugin_registers_without_importing_modeling(tmp_path):
    """LeRobot imports every plugin on each CLI start: registering the types must stay light."""
    import subprocess

    code = (
        "import sys, lerobot_policy_class\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "assert {'class_knn', 'class_diffusion'} <= set(PreTrainedConfig.get_known_choices())\n"
        "print(sorted(m for m in sys.modules if 'modeling_class' in m or m == 'numba'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"  # neither the modeling code nor numba (the DTW engines) at start-up


def test_every_config_field_is_documented():
    """Each field a config class declares itself is named in its docstring (LeRobot's base fields are
    documented on PreTrainedConfig / DiffusionConfig)."""
    import dataclasses

    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_class import ClassDiffusionConfig, ClassKnnConfig

    for cls, base in ((ClassKnnConfig, "PreTrainedConfig"), (ClassDiffusionConfig, DiffusionConfig)):
        own = set(cls.__annotations__)
        assert own, cls
        doc = cls.__doc__ or ""
        missing = sorted(f for f in own if f not in doc)
        assert missing == [], (cls.__name__, missing)
        names = {f.name for f in dataclasses.fields(cls)}
        assert own <= names, base
