"""The published schemas (docs/schema/) and the generated pages (docs/guide/case-keys.md,
docs/guide/cli.md, docs/dev/layout.md) are generated from the code and agree with it: shipped files equal to a fresh generation, every shipped case file valid, the case
schema refusing what ``sphpoisson check`` refuses, and every summary valid.  (conftest.py also
validates every ``summary.json`` the test session wrote.)
"""

import glob
import json
import os

import pytest

from conftest import ROOT
from sph_helpers import collective_check

jsonschema = pytest.importorskip("jsonschema")

DOCS = os.path.join(ROOT, "docs")
CASES = sorted(glob.glob(os.path.join(ROOT, "cases", "*.toml")))


def _shipped(name):
    with open(os.path.join(DOCS, "schema", name)) as f:
        return json.load(f)


def test_shipped_schemas_and_key_reference_are_the_generated_ones():
    from sphpoisson import schema
    assert _shipped("case.schema.json") == schema.case_schema(), "stale: run bash scripts/schemas"
    assert _shipped("summary.schema.json") == schema.summary_schema(), "stale: run bash scripts/schemas"
    with open(os.path.join(DOCS, "guide", "case-keys.md")) as f:
        assert f.read() == "\n".join(schema.key_reference()) + "\n", "stale: run bash scripts/schemas"
    jsonschema.Draft202012Validator.check_schema(schema.case_schema())
    jsonschema.Draft202012Validator.check_schema(schema.summary_schema())


@pytest.mark.parametrize("page,generate", [("guide/cli.md", "cli_reference"), ("dev/layout.md", "layout_reference")])
def test_generated_pages_are_the_generated_ones(page, generate):
    from sphpoisson import docgen
    with open(os.path.join(DOCS, page)) as f:
        assert f.read() == "\n".join(getattr(docgen, generate)()) + "\n", f"stale {page}: run bash scripts/schemas"


def test_the_layout_page_lists_every_module():
    from sphpoisson import docgen
    page = "\n".join(docgen.layout_reference())
    package = os.path.join(ROOT, "sphpoisson")
    for path in glob.glob(os.path.join(package, "**", "*.py"), recursive=True):
        name = os.path.relpath(path, package)
        if os.path.basename(name) == "__init__.py":
            name = os.path.dirname(name) + "/"
        assert f"`{name}`" in page or name == "/", f"{name} missing from docs/dev/layout.md"


def test_the_cli_page_lists_every_command_and_option():
    from sphpoisson import cli, docgen
    page = "\n".join(docgen.cli_reference())
    sub = next(a for a in cli.build_parser()._actions if a.dest == "command")
    for name, parser in sub.choices.items():
        assert f"## `{name}`" in page, name
        for action in parser._actions:
            for option in action.option_strings:
                assert option in page or option in ("-h", "--help"), (name, option)


def test_every_case_key_is_documented_and_typed():
    from sphpoisson import case, schema
    keys = schema.case_key_schemas()
    assert list(keys) == list(case.SCHEMA)
    for key, s in keys.items():
        assert s["description"] and ("type" in s or "oneOf" in s or "enum" in s), key


@pytest.mark.parametrize("path", CASES, ids=os.path.basename)
def test_shipped_case_files_are_valid(path):
    from sphpoisson.case import read_toml
    jsonschema.validate(read_toml(path), _shipped("case.schema.json"))


@pytest.mark.parametrize("override", [
    "sph.kernel='nope'", "particles.eta=0.7", "solver.rtol=0", "domain.dim=4", "boundary.method=3",
    "sph.bogus=1", "particles.n=[0,4]", "boundary.periodic=['w']", "output.vtu='yes'",
    "boundary.conditions.xmin={type='robin'}",
])
def test_the_case_schema_refuses_what_check_refuses(override):
    from sphpoisson.case import CaseError, apply_overrides, parse_override, read_toml, resolve
    raw = apply_overrides(read_toml(os.path.join(ROOT, "cases", "poisson2d.toml")), [parse_override(override)])
    with pytest.raises(CaseError, match=override.split("=")[0].split(".")[0]):
        resolve(raw)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(raw, _shipped("case.schema.json"))


def test_a_case_without_its_required_keys_is_invalid():
    from sphpoisson.case import read_toml
    raw = read_toml(os.path.join(ROOT, "cases", "poisson2d.toml"))
    del raw["problem"]["source"]
    with pytest.raises(jsonschema.ValidationError, match="source"):
        jsonschema.validate(raw, _shipped("case.schema.json"))
    raw = {"task": "operators", "operators": {}}
    with pytest.raises(jsonschema.ValidationError, match="field"):
        jsonschema.validate(raw, _shipped("case.schema.json"))


@pytest.mark.mpi
@pytest.mark.parametrize("sets", [[], ["method='fd'"], ["task='operators'", "operators.field='x*y'"]],
                         ids=["sph", "fd", "operators"])
def test_summaries_of_every_kind_validate(comm, mpi_tmp_path, sets):
    from sphpoisson.case import load_case
    from sphpoisson.pipeline import run
    out = mpi_tmp_path / "s"
    run(comm, load_case(os.path.join(ROOT, "cases", "poisson2d.toml"), ["particles.n=[12,12]", *sets]),
        out_dir=str(out))

    def check():
        with open(out / "summary.json") as f:
            summary = json.load(f)
        jsonschema.validate(summary, _shipped("summary.schema.json"))
        broken = dict(summary)
        del broken["timings"]
        with pytest.raises(jsonschema.ValidationError, match="timings"):
            jsonschema.validate(broken, _shipped("summary.schema.json"))
    collective_check(comm, check)
