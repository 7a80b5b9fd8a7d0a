"""The generated pages of ``docs/``: the command-line reference and the module layout, with the schemas.

``bash scripts/schemas`` calls :func:`write`; ``tests/test_schema.py`` fails when a shipped page
differs from a fresh generation.  Everything here is read from the code: the command line from
:func:`sphpoisson.cli.build_parser` and the module docstring of :mod:`sphpoisson.cli`, the layout
from the docstring of ``sphpoisson/__init__.py`` (the layers) and the first paragraph of each
module's and package's docstring.  The schemas and ``docs/guide/case-keys.md`` are
:func:`sphpoisson.schema.write`'s.
"""

import argparse
import ast
import os
import pathlib
import re

PACKAGE = pathlib.Path(__file__).resolve().parent


def _markdown(text):
    """reStructuredText roles and literals of a docstring as Markdown code spans."""
    text = re.sub(r":\w+:`~?\.?([\w.]+)`", lambda m: f"`{m.group(1)}`", text)
    return text.replace("``", "`")


def _paragraphs(doc):
    return [" ".join(p.split()) for p in doc.strip().split("\n\n") if p.strip()]


def _docstring(path):
    return ast.get_docstring(ast.parse(path.read_text())) or ""


def _argument(action):
    """The name of one argparse argument as the usage line writes it, and its help."""
    if not action.option_strings:
        name = (action.metavar or action.dest.upper()) + (" ..." if action.nargs == "+" else "")
    else:
        name = " / ".join(action.option_strings)
        if action.nargs != 0 and not isinstance(action, argparse.BooleanOptionalAction):
            name += f" {action.metavar or action.dest.upper()}"
    return name, (action.help or "").replace("|", "/")


def cli_reference():
    """The command-line reference as Markdown lines.  Not collective."""
    from . import cli
    parser = cli.build_parser()
    paragraphs = [_markdown(p) for p in _paragraphs(cli.__doc__)]
    lines = ["# The command line", "",
             "Generated from the code by `bash scripts/schemas` (`sphpoisson/docgen.py`, reading",
             "`sphpoisson/cli.py`'s parser); `sphpoisson COMMAND --help` prints the same.", "",
             f"{parser.description}", "", "```"]
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {c.dest: c.help for c in sub._choices_actions}
    arguments = {name: [a for a in p._actions if not isinstance(a, argparse._HelpAction)]
                 for name, p in sub.choices.items()}
    for name, actions in arguments.items():
        usage = [(f"[{_argument(a)[0]}]" + (" ..." if isinstance(a, argparse._AppendAction) else ""))
                 if a.option_strings else _argument(a)[0] for a in actions]
        lines.append(" ".join(["sphpoisson", name] + usage))
    lines += ["sphpoisson --version", "```", ""]
    for name, actions in arguments.items():
        lines += [f"## `{name}`", "", f"{helps[name][0].upper()}{helps[name][1:]}.", ""]
        if actions:
            lines += ["| argument | meaning |", "|---|---|"]
            lines += [f"| `{_argument(a)[0]}` | {_argument(a)[1]}"
                      f"{' (repeatable)' if isinstance(a, argparse._AppendAction) else ''} |" for a in actions]
            lines.append("")
    lines += ["## PETSc options, exit statuses and errors", ""]
    for para in paragraphs[2:]:
        lines += [para, ""]
    return lines[:-1]


def declared_layers():
    """``[(layer name, [module or package names])]``, lowest first, from the package docstring:
    the lines ``N. name: module module ...`` after the line ``Layers`` (tests/test_layers.py
    checks the imports against them).  Not collective."""
    doc = _docstring(PACKAGE / "__init__.py")
    layers = []
    for line in doc.split("Layers", 1)[1].splitlines():
        m = re.match(r"\s*\d+\.\s+(\w+):\s+(.*)$", line)
        if m:
            layers.append((m.group(1), m.group(2).split()))
        elif layers and line.strip() and re.match(r"\s{6,}\S", line):
            layers[-1][1].extend(line.split())
        elif layers and not line.strip():
            break
    return layers


def _summary(path):
    paragraphs = _paragraphs(_docstring(path))
    return _markdown(paragraphs[0]).replace("|", "/") if paragraphs else ""


def layout_reference():
    """The module layout as Markdown lines.  Not collective."""
    doc = _paragraphs(_docstring(PACKAGE / "__init__.py"))
    lines = ["# Where everything lives", "",
             "Generated from the code by `bash scripts/schemas` (`sphpoisson/docgen.py`): the layers are",
             "those of the docstring of `sphpoisson/__init__.py`, each line below is the first paragraph of",
             "a module's or package's docstring.  Adding a kernel, form, operator, treatment, shape or",
             "output format: [extending.md](extending.md); the tests: [testing.md](testing.md).", "",
             "The package is one pipeline whose data flow one way: a case file becomes a particle set, the",
             "set is partitioned over the ranks, the SPH Laplacian is assembled into PETSc rows with the",
             "boundary particles substituted, PETSc solves, and the errors, fields and summary are written.",
             ""]
    for paragraph in doc[1:3]:
        lines += [_markdown(paragraph).rstrip(":") + ("." if paragraph.endswith(":") else ""), ""]
    for number, (layer, members) in enumerate(declared_layers(), 1):
        lines += [f"## {number}. {layer}", "", "| module | holds |", "|---|---|"]
        for member in members:
            folder = PACKAGE / member
            if folder.is_dir():
                lines.append(f"| `{member}/` | {_summary(folder / '__init__.py')} |")
                for module in sorted(folder.glob("*.py")):
                    if module.name != "__init__.py":
                        lines.append(f"| `{member}/{module.name}` | {_summary(module)} |")
            else:
                lines.append(f"| `{member}.py` | {_summary(PACKAGE / (member + '.py'))} |")
        lines.append("")
    c_files = sorted(p.name for p in PACKAGE.glob("*.[ch]"))
    lines += ["## Outside the package", "",
              f"The C sources of `compiled.py`: {', '.join(f'`{name}`' for name in c_files)} (built by `setup.py`).",
              "`cases/` holds the case files and `cases/studies/` the study files; `scripts/` the tools",
              "(`install`, `env.sh`, `demo`, `test`, `schemas`, `bench`, the table generators); `tests/`",
              "the tests ([testing.md](testing.md)); `docs/` this documentation; `dev/` the fresh-machine",
              "check of the two commands."]
    return lines


def write(directory):
    """Write every generated page under ``directory`` (``docs/``): the schemas and case keys
    (:func:`sphpoisson.schema.write`), ``guide/cli.md`` and ``dev/layout.md``; return the paths.
    Not collective."""
    from . import schema
    from .atomic import atomic_write_text
    paths = schema.write(directory)
    pages = {os.path.join(directory, "guide", "cli.md"): cli_reference(),
             os.path.join(directory, "dev", "layout.md"): layout_reference()}
    for path, lines in pages.items():
        os.makedirs(os.path.dirname(path), exist_ok=True)
        atomic_write_text(path, "\n".join(lines) + "\n")
    return paths + list(pages)
