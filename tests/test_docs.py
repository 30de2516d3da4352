"""The README's and docs/' code blocks work as written.

Every fenced block names its language. A command block (bash) either runs here, as
written, within `TIMEOUT` seconds, or is marked long by an HTML comment on the line
right before it (`<!-- long: why -->`): a new unmarked block that cannot run cheaply
fails. Python blocks run too, or, when marked long, have their imports checked; TOML
blocks must resolve as configs. Commands run in a fresh folder holding the run folders
that the docs' `pcljax plot` examples draw (`PLOTTED`), made from metrics alone.
"""

from __future__ import annotations

import ast
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
COMMANDS = ("bash", "sh", "shell")
LONG = re.compile(r"^\s*<!--\s*long\b.*-->\s*$")
FENCE = re.compile(r"^(?P<indent>\s*)```(?P<lang>\S*)\s*$")
#: seconds one cheap block may take (a training that slipped in unmarked fails)
TIMEOUT = 30
#: the run folders the docs' plot examples name, and each one's curriculum
PLOTTED = {"runs/dc-uniform": "uniform", "runs/dc-pcl": "pcl"}


class Block(NamedTuple):
    where: str  # page:line of the opening fence
    lang: str
    text: str
    long: bool


def blocks(text: str, page: str) -> list[Block]:
    """The fenced blocks of a markdown text, each with whether the line before it marks
    it long. Fences may be indented (in lists); a block ends at a bare fence."""
    lines, found, i = text.splitlines(), [], 0
    while i < len(lines):
        opening = FENCE.match(lines[i])
        if opening is None:
            i += 1
            continue
        indent = len(opening["indent"])
        end = next((j for j in range(i + 1, len(lines))
                    if lines[j].strip() == "```"), None)
        assert end is not None, f"{page}:{i + 1}: the block is not closed"
        body = "\n".join(line[indent:] for line in lines[i + 1:end])
        long = i > 0 and LONG.match(lines[i - 1]) is not None
        found.append(Block(f"{page}:{i + 1}", opening["lang"], body + "\n", long))
        i = end + 1
    return found


ALL = [b for page in PAGES for b in blocks(page.read_text(), page.relative_to(ROOT).as_posix())]


def of(langs: tuple[str, ...], long: bool | None = None) -> list:
    return [pytest.param(b, id=b.where) for b in ALL
            if b.lang in langs and (long is None or b.long == long)]


def test_blocks_are_found_with_their_marks():
    text = ("Intro\n\n<!-- long: trains -->\n```bash\npcljax train\n```\n\n"
            "- a list item:\n\n  ```bash\n  pcljax config list\n  ```\n"
            "<!-- long -->\n\n```toml\n[vary]\n```\n")
    assert blocks(text, "t.md") == [
        Block("t.md:4", "bash", "pcljax train\n", True),
        Block("t.md:10", "bash", "pcljax config list\n", False),
        # a blank line between the mark and the fence: not marked
        Block("t.md:15", "toml", "[vary]\n", False)]


def test_every_block_names_its_language():
    unnamed = [b.where for b in ALL if not b.lang]
    assert not unnamed, f"blocks without a language (```bash, ```text, ...): {unnamed}"


def test_the_readme_is_an_entry_point():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 200
    quick = [b for b in blocks(readme, "README.md") if b.lang == "bash"][0]
    assert quick.text.count("pcljax train") == 1 and "pytest" in quick.text


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """A folder with the run folders of `PLOTTED`: config and metrics, no checkpoint."""
    from pcljax import io
    from pcljax.config_files import resolve
    from pcljax.runs import run_table

    folder = tmp_path_factory.mktemp("docs")
    for name, curriculum in PLOTTED.items():
        config = resolve(curriculum=curriculum, seeds=3, steps=10000)
        io.create_run_dir(folder / name, config, runs=run_table(config))
        for step, coverage in ((5000, [0.1, 0.0, 0.2]), (10000, [0.3, 0.4, 0.2])):
            io.append_metrics(folder / name, {
                "step": step, "coverage": coverage,
                "chosen_goals": [[[0.5], [-0.2]], [[0.1]], [[0.9], [0.0]]]})
    return folder


def run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    """`args` in `cwd` with this interpreter's scripts (`pcljax`, `python`) first on the
    PATH and this checkout's packages importable."""
    env = {**os.environ, "MPLBACKEND": "Agg",
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT),
                                                       os.environ.get("PYTHONPATH")]))}
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=TIMEOUT)


@pytest.mark.parametrize("block", of(COMMANDS, long=False))
def test_command_block_runs(block: Block, workdir: Path):
    done = run(["bash", "-euo", "pipefail", "-c", block.text], workdir)
    assert done.returncode == 0, f"{block.where}:\n{block.text}\n{done.stderr[-2000:]}"


@pytest.mark.parametrize("block", of(("python",)))
def test_python_block(block: Block, workdir: Path):
    """Unmarked blocks run whole; long ones run their imports only."""
    code = block.text
    if block.long:
        tree = ast.parse(code)
        code = ast.unparse([s for s in tree.body if isinstance(s, ast.Import | ast.ImportFrom)])
        assert code, f"{block.where}: a long Python block without imports checks nothing"
    done = run([sys.executable, "-c", code], workdir)
    assert done.returncode == 0, f"{block.where}:\n{code}\n{done.stderr[-2000:]}"


@pytest.mark.parametrize("block", of(("toml",)))
def test_toml_block_is_a_config(block: Block, tmp_path: Path):
    from pcljax.config_files import resolve

    path = tmp_path / "block.toml"
    path.write_text(block.text)
    resolve(path)  # raises ConfigError on a malformed or invalid config


def generated_hook():
    """docs/hooks/generated.py, which writes the config and CLI references."""
    spec = importlib.util.spec_from_file_location("generated", ROOT / "docs/hooks/generated.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_config_reference_has_every_field_with_its_meaning():
    import dataclasses

    from pcljax.config import TrainConfig

    hook = generated_hook()
    for _, cls in hook.sections(TrainConfig):
        docs = hook.attribute_docs(cls)
        missing = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]
        assert not missing, f"{cls.__name__}: fields without an attribute docstring: {missing}"
    table = hook.config_reference()
    assert "| `pcl.mdn.lambda2` | `float` | `0.1` | yes |" in table
    assert "| `mega.initial_cutoff` | `float` | `-3.0` | yes, with mega.use\\_cutoff |" in table


def test_the_cli_reference_has_every_command_and_option():
    import typer.main

    from pcljax.cli import app

    text = generated_hook().cli_reference()
    root = typer.main.get_command(app)
    for name, command in root.commands.items():
        for sub in getattr(command, "commands", {name: command}).values():
            path = "pcljax " + (name if sub is command else f"{name} {sub.name}")
            assert f"## `{path}`" in text, path
            for param in sub.params:
                assert f"`{param.opts[0]}" in text or f"`{param.name}" in text, (path, param)


def test_every_figure_is_shown():
    """Each PNG under docs/figures appears on a page (or is removed)."""
    text = "\n".join(page.read_text() for page in PAGES)
    figures = sorted((ROOT / "docs").glob("figures/**/*.png"))
    unshown = [f.relative_to(ROOT / "docs").as_posix() for f in figures
               if f.relative_to(ROOT / "docs").as_posix() not in text]
    assert not unshown, f"figures no page shows: {unshown}"


def test_every_module_is_on_a_reference_page():
    """Each module of pcljax and envs is documented on one page of docs/reference/ (the
    command line, `cli` and any `cli_*`, has its own generated page)."""
    text = "\n".join(p.read_text() for p in (ROOT / "docs/reference").glob("*.md"))
    shown = re.findall(r"^::: (\S+)$", text, re.M)
    modules = [f"{p.parent.name}.{p.stem}" for folder in ("pcljax", "envs")
               for p in sorted((ROOT / folder).glob("*.py"))
               if p.stem not in ("__init__", "__main__", "cli") and not p.stem.startswith("cli_")]
    assert sorted(shown) == sorted(dict.fromkeys(shown)), "a module on two pages"
    assert not set(modules) - set(shown), f"modules on no page: {set(modules) - set(shown)}"
