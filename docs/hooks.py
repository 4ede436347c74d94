"""MkDocs hooks: the pages that are computed while the site is built.

- Every ``docs/tutorials/*.py`` script is run (each in its own subprocess, fixed
  seeds, ``MPLBACKEND=Agg``, a scratch folder as its working directory) and turned
  into ``tutorials/<name>.md``: the module docstring is the page's introduction, each
  ``# %% [markdown]`` cell is prose, and each ``# %%`` cell is shown as code followed
  by what it printed and the PNG figures it saved. A script that raises fails the
  build.
- The marker ``<!-- iddc-cli -->`` in ``cli.md`` is replaced by the ``--help`` text of
  every ``iddc`` command, taken from the Typer app of the installed package, and
  ``<!-- iddc-config-default -->`` in ``configuration.md`` by the resolved default
  config.

Run as a script (``python docs/hooks.py SCRIPT OUTDIR``) this file is the runner
the build starts for one tutorial: it turns on JAX's compilation cache as the
``iddc`` command does, executes SCRIPT cell by cell in OUTDIR and writes
``cells.json`` there.
"""

from __future__ import annotations

import ast
import contextlib
import io
import json
import os
import re
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

TUTORIALS = Path(__file__).parent / "tutorials"
CLI_MARKER = "<!-- iddc-cli -->"
CONFIG_MARKER = "<!-- iddc-config-default -->"
#: a tutorial that runs longer than this fails the build (each takes about 30 s on 2 cores)
TIMEOUT_S = 600
_CELL = re.compile(r"^# %%(.*)$")
# the package's docstrings are numpydoc with Sphinx roles and ``.. math::`` blocks,
# which Markdown renders literally: the API pages turn them into math and links
_MATH_BLOCK = re.compile(
    r"<p>\.\. math::</p>\s*"
    r"<div class=\"highlight\"><pre><span></span><code>(.*?)</code></pre></div>",
    re.DOTALL,
)
_MATH_ROLE = re.compile(r":math:<code>(.*?)</code>", re.DOTALL)
_XREF_ROLE = re.compile(
    r":(?:class|func|meth|mod|attr|data|exc|obj):<code>(~?)([\w.]+)(?:\s+&lt;([\w.]+)&gt;)?</code>"
)


# ------------------------------------------------------------------ the runner
def split_cells(source: str) -> tuple[str, list[dict[str, Any]]]:
    """The module docstring and the cells of a ``# %%`` script (1-based start lines)."""
    docstring = ast.get_docstring(ast.parse(source)) or ""
    cells: list[dict[str, Any]] = []
    for number, line in enumerate(source.splitlines(), start=1):
        match = _CELL.match(line)
        if match:
            kind = "markdown" if "[markdown]" in match.group(1) else "code"
            cells.append({"kind": kind, "start": number + 1, "lines": []})
        elif cells:
            cells[-1]["lines"].append(line)
    for cell in cells:
        lines = cell.pop("lines")
        if cell["kind"] == "markdown":
            lines = [re.sub(r"^# ?", "", ln) for ln in lines]
        text = "\n".join(lines).rstrip("\n")
        cell["text"] = text.lstrip("\n")
        cell["start"] += len(text) - len(cell["text"])  # the first line shown
    return docstring, [c for c in cells if c["text"].strip()]


def run_script(script: Path, outdir: Path) -> None:
    """Execute ``script`` cell by cell in ``outdir``; write ``outdir/cells.json``."""
    source = script.read_text(encoding="utf-8")
    docstring, cells = split_cells(source)
    os.chdir(outdir)
    namespace: dict[str, Any] = {"__name__": "__main__", "__file__": str(script)}
    seen: set[str] = set()
    start = time.perf_counter()
    for cell in cells:
        if cell["kind"] != "code":
            continue
        code = compile("\n" * (cell["start"] - 1) + cell["text"], str(script), "exec")
        buffer = io.StringIO()
        error = None
        with contextlib.redirect_stdout(buffer), contextlib.redirect_stderr(buffer):
            try:
                exec(code, namespace)
            except BaseException:
                error = traceback.format_exc()
        if error is not None:
            sys.stderr.write(buffer.getvalue() + error)
            sys.exit(1)
        cell["output"] = buffer.getvalue()
        figures = sorted(p.name for p in outdir.glob("*.png") if p.name not in seen)
        seen.update(figures)
        cell["figures"] = figures
    result = {"docstring": docstring, "cells": cells, "seconds": time.perf_counter() - start}
    (outdir / "cells.json").write_text(json.dumps(result), encoding="utf-8")


# ---------------------------------------------------------------- the pages
def _page(name: str, result: dict[str, Any]) -> str:
    title, _, intro = result["docstring"].partition("\n")
    parts = [f"# {title.strip()}", intro.strip()]
    for cell in result["cells"]:
        if cell["kind"] == "markdown":
            parts.append(cell["text"])
            continue
        parts.append(f"```python\n{cell['text']}\n```")
        if cell["output"].strip():
            parts.append(f'```text title="Output"\n{cell["output"].rstrip()}\n```')
        parts.extend(f"![{Path(f).stem}]({f})" for f in cell["figures"])
    parts.append(
        f"---\n\n*This page is [`{name}.py`]({name}.py), run while the documentation was "
        f"built ({result['seconds']:.0f} s); `mkdocs build` fails if it raises.*"
    )
    return "\n\n".join(parts) + "\n"


def _add_page(files: Any, config: Any, script: Path, outdir: Path) -> None:
    """Add a tutorial's page and its figures (generated files) to the site's files."""
    from mkdocs.structure.files import File

    result = json.loads((outdir / "cells.json").read_text(encoding="utf-8"))
    folder = script.parent.relative_to(Path(config["docs_dir"]).resolve()).as_posix()
    page = _page(script.stem, result)
    files.append(File.generated(config, f"{folder}/{script.stem}.md", content=page))
    for cell in result["cells"]:
        for figure in cell.get("figures", []):
            data = (outdir / figure).read_bytes()
            files.append(File.generated(config, f"{folder}/{figure}", content=data))


def on_files(files: Any, config: Any) -> Any:
    """Run every tutorial (concurrently) and add its page and figures to the site."""
    from mkdocs.exceptions import PluginError

    scripts = sorted(p.resolve() for p in TUTORIALS.glob("*.py"))
    env = {**os.environ, "PYTHONHASHSEED": "0", "MPLBACKEND": "Agg"}
    with tempfile.TemporaryDirectory(prefix="iddc-docs-") as scratch:
        jobs = []
        try:
            for script in scripts:
                outdir = Path(scratch) / script.stem
                outdir.mkdir()
                command = [sys.executable, str(Path(__file__).resolve()), str(script), str(outdir)]
                proc = subprocess.Popen(
                    command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
                )
                jobs.append((script, outdir, proc))
            for script, outdir, proc in jobs:
                try:
                    log, _ = proc.communicate(timeout=TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    raise PluginError(
                        f"tutorial {script.name} ran longer than {TIMEOUT_S} s"
                    ) from None
                if proc.returncode != 0:
                    raise PluginError(f"tutorial {script.name} failed:\n{log[-4000:]}")
                _add_page(files, config, script, outdir)
        finally:
            for _, _, proc in jobs:  # a failed build leaves no tutorial running
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
    return files


def cli_reference() -> str:
    """The ``--help`` text of ``iddc`` and of each of its commands, as Markdown sections."""
    import typer
    from typer.testing import CliRunner

    from iddc.cli import app

    runner = CliRunner()
    env = {"COLUMNS": "96", "NO_COLOR": "1", "TERM": "dumb"}

    def section(path: list[str]) -> str:
        result = runner.invoke(app, [*path, "--help"], env=env, terminal_width=96)
        if result.exit_code != 0:
            raise RuntimeError(f"iddc {' '.join(path)} --help failed: {result.output}")
        return f"## `{' '.join(['iddc', *path])}`\n\n```text\n{result.output.rstrip()}\n```"

    def commands(group: Any, path: list[str]) -> list[list[str]]:
        out = []
        for name, command in group.commands.items():
            sub = [*path, name]
            out.extend(commands(command, sub) if hasattr(command, "commands") else [sub])
        return out

    paths = [[], *commands(typer.main.get_command(app), [])]
    return "\n\n".join(section(path) for path in paths)


def _xref(match: re.Match[str], module: str) -> str:
    short, name, target = match.group(1), match.group(2), match.group(3)
    shown = name.rsplit(".", 1)[-1] if short else name.lstrip(".")
    name = target or name  # ``title <target>``
    if name.startswith("iddc."):
        targets = f'identifier="{name}"'
    else:  # relative to the documented module, or a top-level name
        bare = name.lstrip(".")
        targets = f'identifier="{module}.{bare}" slug="iddc.{bare}"'
    return f"<autoref optional {targets}><code>{shown}</code></autoref>"


def on_page_content(html: str, page: Any, config: Any, files: Any) -> str:
    """On the API pages: ``.. math::`` and ``:math:`` as MathJax, roles as links."""
    if not page.file.src_uri.startswith("api/"):
        return html
    stem = Path(page.file.src_uri).stem
    module = "iddc" if stem == "index" else f"iddc.{stem}"
    html = _MATH_BLOCK.sub(lambda m: f'<div class="arithmatex">\\[{m.group(1)}\\]</div>', html)
    html = _MATH_ROLE.sub(lambda m: f'<span class="arithmatex">\\({m.group(1)}\\)</span>', html)
    return _XREF_ROLE.sub(lambda m: _xref(m, module), html)


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    """Fill in the commands' help text and the resolved default config."""
    if CLI_MARKER in markdown:
        markdown = markdown.replace(CLI_MARKER, cli_reference())
    if CONFIG_MARKER in markdown:
        from iddc.config import RunConfig

        markdown = markdown.replace(CONFIG_MARKER, f"```yaml\n{RunConfig().to_yaml()}```")
    return markdown


if __name__ == "__main__":
    import iddc

    # like the iddc command: JAX's persistent compilation cache (off with
    # IDDC_JAX_CACHE=off), so that a later build loads the tutorials' programs
    iddc.use_compilation_cache()
    iddc.prefer_fast_compilation()  # before the tutorial starts JAX, as the command line
    run_script(Path(sys.argv[1]), Path(sys.argv[2]))
