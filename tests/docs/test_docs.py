"""The README and docs/ say what the code does: the fresh-machine commands, the `--policy.*` flags they name,
the generated configuration reference, the README's size and its links. Fast: no subprocesses."""

from __future__ import annotations

import dataclasses
import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
DOCS = ROOT / "docs"

MAIN_JOB = (
    "python -m venv .venv && . .venv/bin/activate && pip install uv && uv pip install --compile-bytecode -e . "
    "&& lerobot-class quickstart"
)
TEST_COMMAND = (
    'python -m venv .venv && . .venv/bin/activate && pip install -q uv && uv pip install -q --compile-bytecode -e ".[dev]" '
    "&& python -m pytest -q"
)
# Flags lerobot's parser handles itself rather than as config fields.
PARSER_FLAGS = {"type", "path"}


def generator():
    """docs/gen_config_reference.py, loaded by path (docs/ is not a package)."""
    path = DOCS / "gen_config_reference.py"
    spec = importlib.util.spec_from_file_location("gen_config_reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def doc_files() -> list[Path]:
    return [README, *sorted(DOCS.rglob("*.md"))]


def test_readme_has_the_fresh_machine_commands_and_ci_runs_the_test_command():
    text = README.read_text()
    assert MAIN_JOB in text
    assert TEST_COMMAND in text
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    install = [line for line in lines if line.startswith("python -m venv")]
    tests = [line for line in lines if line.startswith("python -m pytest")]
    assert len(install) == 1 and len(tests) == 1
    assert f"{install[0]} && {tests[0]}" == TEST_COMMAND  # CI runs the README's command, lint in between
    assert (
        lines.index(install[0]) < lines.index("ruff check . && ruff format --check .") < lines.index(tests[0])
    )


def test_every_policy_flag_in_the_docs_is_a_config_field():
    configs = generator().policy_configs()
    assert {"class_knn", "class_diffusion"} <= set(configs)
    fields = {f.name for cls in configs.values() for f in dataclasses.fields(cls)} | PARSER_FLAGS
    unknown = {}
    for path in doc_files():
        for name in re.findall(r"--policy\.([A-Za-z_]\w*)", path.read_text()):
            if name not in fields:
                unknown.setdefault(str(path.relative_to(ROOT)), set()).add(name)
    assert unknown == {}, f"--policy.<field> flags that no registered config has: {unknown}"


def test_configuration_reference_is_current():
    current = (DOCS / "configuration.md").read_text()
    assert current == generator().render(), (
        "docs/configuration.md is out of date: run `python docs/gen_config_reference.py`"
    )


def test_readme_is_short_and_undated():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    assert re.findall(r"\d{4}-\d{2}-\d{2}", text) == []


def test_relative_links_point_to_files_that_exist():
    missing = []
    for path in doc_files():
        for target in re.findall(r"\]\(([^)\s]+)\)", path.read_text()):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
                continue  # a URL or an anchor on the same page
            if not (path.parent / target.split("#")[0]).exists():
                missing.append(f"{path.relative_to(ROOT)}: {target}")
    assert missing == []
