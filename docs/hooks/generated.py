"""mkdocs hook: the pages generated from the code, so that they cannot drift from it.

A page's line `<!-- generated: NAME -->` is replaced by `GENERATORS[NAME]()`: the config
reference from the schema (`pcljax.config`, its fields' attribute docstrings) and the
CLI reference from the Typer app (`pcljax.cli.app`). Neither imports JAX.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import re
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

MARKER = re.compile(r"^<!-- generated: (?P<name>[\w-]+) -->$", re.M)
#: a code span, left as it is by `escape`
CODE = re.compile(r"(`[^`]*`)")


def escape(text: str) -> str:
    """`text` safe in a markdown table cell: pipes, HTML and emphasis marks escaped
    outside code spans."""
    parts = CODE.split(text)
    for i in range(0, len(parts), 2):
        parts[i] = (parts[i].replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
                    .replace("*", r"\*").replace("_", r"\_").replace("|", r"\|"))
    return "".join(parts)


def attribute_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass and its bases: the string literal on the
    line after each field."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__[:-1]):
        body = ast.parse(inspect.getsource(klass)).body[0].body
        for field, after in zip(body, body[1:], strict=False):
            if (isinstance(field, ast.AnnAssign) and isinstance(after, ast.Expr)
                    and isinstance(after.value, ast.Constant)
                    and isinstance(after.value.value, str)):
                docs[field.target.id] = inspect.cleandoc(after.value.value)
    return docs


def meaning_and_source(doc: str) -> tuple[str, str]:
    """A field docstring's first paragraph in one line, and its "Source:" paragraph."""
    paragraphs = [" ".join(p.split()) for p in doc.split("\n\n")]
    source = next((p.removeprefix("Source:").strip() for p in paragraphs
                   if p.startswith("Source:")), "")
    return paragraphs[0], source[:1].upper() + source[1:]


def toml_value(value: Any) -> str:
    """A default as it reads in a config file (`unset` for None)."""
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, tuple):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return repr(value)


def sections(cls: type, prefix: str = "") -> Iterator[tuple[str, type]]:
    """The config class and its nested sections, depth first, each with its dotted name."""
    yield prefix, cls
    for field in dataclasses.fields(cls):
        if field.default_factory is not dataclasses.MISSING and \
                dataclasses.is_dataclass(field.default_factory):
            yield from sections(field.default_factory, f"{prefix}{field.name}.")


def config_reference() -> str:
    """One table per config section: field, type, default, traced, meaning, source."""
    from pcljax.config import TrainConfig

    out = []
    for prefix, cls in sections(TrainConfig):
        docs, nested = attribute_docs(cls), []
        when = getattr(cls, "WHEN", None)
        title = f"`[{prefix.rstrip('.')}]`" if prefix else "Top level"
        out += [f"## {title}", "", escape(inspect.cleandoc(cls.__doc__ or "")).split("\n\n")[0]
                .replace("\n", " "), ""]
        if when is not None:
            out += [f"Acts under {escape(when.needs)}.", ""]
        out += ["| field | type | default | traced | meaning | default's source |",
                "| --- | --- | --- | --- | --- | --- |"]
        for field in dataclasses.fields(cls):
            if dataclasses.is_dataclass(field.default_factory):
                nested.append(field.name)
                continue
            default = field.default if field.default is not dataclasses.MISSING \
                else field.default_factory()
            traced = "no"
            if field.metadata.get("traced"):
                condition = field.metadata.get("when")
                traced = "yes" + (f", with {condition.needs}" if condition else "")
            meaning, source = meaning_and_source(docs[field.name])
            out.append(f"| `{prefix}{field.name}` | `{field.type}` | `{toml_value(default)}` "
                       f"| {escape(traced)} | {escape(meaning)} | {escape(source)} |")
        if nested:
            out += ["", "Sections: " + ", ".join(f"`{prefix}{n}`" for n in nested) + "."]
        out.append("")
    return "\n".join(out)


def cli_reference() -> str:
    """Each command of `pcljax.cli.app`: its usage, its help, a table of its options,
    all as `--help` prints them."""
    import typer.main
    from typer import Context

    from pcljax.cli import app

    def commands(command: Any, ctx: Any) -> Iterator[tuple[Any, Any]]:
        for name, sub in getattr(command, "commands", {}).items():
            sub_ctx = Context(sub, info_name=name, parent=ctx)
            if getattr(sub, "commands", None):
                yield from commands(sub, sub_ctx)
            else:
                yield sub, sub_ctx

    root = typer.main.get_command(app)
    out = []
    for command, ctx in commands(root, Context(root, info_name="pcljax")):
        usage = " ".join([ctx.command_path, *command.collect_usage_pieces(ctx)])
        out += [f"## `{ctx.command_path}`", "", "```text", usage, "```", "",
                " ".join(inspect.cleandoc(command.help or "").split()), "",
                "| option | what |", "| --- | --- |"]
        for param in command.get_params(ctx):
            if param.name == "help":
                continue
            names, help_text = param.get_help_record(ctx) or (param.name, "")
            out.append(f"| `{names}` | {escape(' '.join(help_text.split()))} |")
        out.append("")
    return "\n".join(out)


GENERATORS: dict[str, Callable[[], str]] = {"config-reference": config_reference,
                                            "cli-reference": cli_reference}


def on_config(config: Any) -> Any:
    """The repository's packages importable by the generators."""
    root = str(Path(config.config_file_path).parent)
    if root not in sys.path:
        sys.path.insert(0, root)
    return config


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """Each `<!-- generated: NAME -->` line replaced by its text."""
    return MARKER.sub(lambda m: GENERATORS[m["name"]](), markdown)
