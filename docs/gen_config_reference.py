"""Write docs/configuration.md from the policy config dataclasses and their docstrings.

    python docs/gen_config_reference.py          # rewrites docs/configuration.md

For each policy type the plugin registers (class_knn, class_diffusion, and class_mlp once its module exists),
and for the plugin's own config base classes (the encoder's fields, shared by class_knn and class_mlp),
the table lists the fields the config class declares itself: name, type, default and the entry of the class
docstring that names the field (`name: text`, or `a, b: text` for several fields, indented under a section
line such as `Encoder:`). A field without an entry is listed with an empty description. Inherited fields
(LeRobot's `PreTrainedConfig`, `DiffusionConfig`) are named, with the class that documents them.
tests/docs/test_docs.py checks that docs/configuration.md equals `render()`.
"""

from __future__ import annotations

import dataclasses
import enum
import importlib
import inspect
import re
from pathlib import Path

OUT = Path(__file__).with_name("configuration.md")
POLICY_TYPES = ("class_knn", "class_diffusion", "class_mlp")
OPTIONAL_MODULES = ("lerobot_class.policies.class_mlp",)  # imported when present: it registers its type

_ENTRY = re.compile(r"^([A-Za-z_]\w*(?:\s*,\s*[A-Za-z_]\w*)*):\s+(.*)$")  # `name: text`, `a, b: text`
_NAMES = re.compile(r"^[A-Za-z_]\w*(?:\s*,\s*[A-Za-z_]\w*)*,$")  # `a, b,`: the names go on on the next line


def policy_configs() -> dict[str, type]:
    """{policy type: config class} for every type of POLICY_TYPES that is registered with LeRobot."""
    import lerobot_class  # noqa: F401  (registers class_knn and class_diffusion)

    for name in OPTIONAL_MODULES:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name is None or not (name == err.name or name.startswith(err.name + ".")):
                raise  # a missing dependency of the module, not the module itself
    from lerobot.configs import PreTrainedConfig

    known = PreTrainedConfig.get_known_choices()
    return {name: known[name] for name in POLICY_TYPES if name in known}


def docstring_entries(cls: type) -> tuple[str, list[tuple[str, str, str]]]:
    """(summary sentence, [(section, field name, description)]) from the class's own docstring.

    A section is a line at the docstring's margin ending in `:` (it may wrap over several lines); its entries
    are the lines indented under it, `name: text` or `a, b: text` (the names may wrap), with continuation
    lines indented further."""
    doc = inspect.cleandoc(cls.__dict__.get("__doc__") or "")
    entries: list[tuple[str, list[str], list[str]]] = []
    summary: list[str] = []
    header: list[str] = []
    section, indent_of_entries, current, pending = "", None, None, ""
    for raw in doc.splitlines():
        line = raw.strip()
        if not line:
            current, header = None, []
            continue
        indent = len(raw) - len(raw.lstrip())
        if indent == 0:
            current, indent_of_entries, pending = None, None, ""
            if not entries:
                summary.append(line)
            header.append(line)
            if line.endswith(":"):
                section, header = " ".join(header)[:-1].strip(), []
            continue
        header = []
        if indent_of_entries in (None, indent):
            line = f"{pending} {line}".strip() if pending else line
            pending = ""
            if _NAMES.match(line):
                pending, indent_of_entries = line, indent
                continue
            match = _ENTRY.match(line)
            if match:
                indent_of_entries = indent
                names = [n.strip() for n in match.group(1).split(",")]
                current = (section, names, [match.group(2).strip()])
                entries.append(current)
                continue
        if current is not None and indent > indent_of_entries:
            current[2].append(line)
    text = " ".join(summary)
    first = re.match(r"^(.*?\.)(\s|$)", text)
    rows = [(sec, name, " ".join(words)) for sec, names, words in entries for name in names]
    return (first.group(1) if first else text), rows


def type_name(t: object) -> str:
    if isinstance(t, str):
        return t
    if isinstance(t, type):
        return t.__name__
    return str(t).replace("typing.", "")


def cli_value(v: object) -> str:
    """A default as it is written on the command line (`null`, `true`, `[64,64]`)."""
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, enum.Enum):
        return str(v.value)
    if isinstance(v, str):
        return v if v else '""'
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(cli_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {cli_value(x)}" for k, x in v.items()) + "}"
    return repr(v)


def default_of(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        return cli_value(f.default)
    if f.default_factory is not dataclasses.MISSING:
        return cli_value(f.default_factory())
    return ""


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _code(text: str) -> str:
    return f"`{_cell(text)}`" if text else ""


def render_config(title: str, cls: type) -> str:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    own = [name for name in inspect.get_annotations(cls) if name in fields]
    summary, entries = docstring_entries(cls)
    described: dict[str, tuple[str, str]] = {}
    for section, name, text in entries:
        if name in own and name not in described:
            described[name] = (section, text)
    order = [name for _, name, _ in entries if name in described]
    order = list(dict.fromkeys(order)) + [name for name in own if name not in described]
    lines = [f"## {title}", "", f"`{cls.__module__}.{cls.__qualname__}`. {summary}".rstrip()]
    section = None
    for name in order:
        this = described.get(name, ("Not in the docstring", ""))[0]
        if this != section:
            section = this
            lines += ["", f"### {section}" if section else "### Fields", "",
                      "| field | type | default | description |", "|---|---|---|---|"]  # fmt: skip
        f = fields[name]
        text = described.get(name, ("", ""))[1]
        lines.append(f"| `{name}` | {_code(type_name(f.type))} | {_code(default_of(f))} | {_cell(text)} |")
    inherited: dict[str, list[str]] = {}
    for name in fields:
        if name in own:
            continue
        owner = next((c for c in cls.__mro__[1:] if name in inspect.get_annotations(c)), None)
        inherited.setdefault(owner.__name__ if owner else "?", []).append(name)
    if inherited:
        lines += ["", "Inherited fields, documented by the class that declares them:", ""]
        for owner, names in inherited.items():
            lines.append(f"- `{owner}`: " + ", ".join(f"`{n}`" for n in names))
    return "\n".join(lines)


def render() -> str:
    """The whole of docs/configuration.md."""
    parts = [
        "# Configuration reference",
        "",
        "Generated by `python docs/gen_config_reference.py` from the config classes and their docstrings. Do",
        "not edit it by hand: `tests/docs/test_docs.py` checks that it is current. Every field is a flag of",
        "`lerobot-train` and `lerobot-eval`: `--policy.<field>=<value>` (`null`, `true` / `false`, `[64,64]`).",
    ]
    configs = policy_configs()
    for policy_type, cls in configs.items():
        parts += ["", render_config(f"`{policy_type}`", cls)]
    for base in shared_bases(configs.values()):
        parts += ["", render_config(f"Shared by several types: `{base.__name__}`", base)]
    return "\n".join(parts) + "\n"


def shared_bases(classes) -> list[type]:
    """The plugin's own config base classes (e.g. the encoder's fields), each documented once."""
    seen: dict[type, None] = {}
    for cls in classes:
        for base in cls.__mro__[1:]:
            if base.__module__.startswith("lerobot_class") and dataclasses.is_dataclass(base):
                seen[base] = None
    return list(seen)


def main() -> None:
    OUT.write_text(render())
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
