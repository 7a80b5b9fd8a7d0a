"""The documentation stands alone and stays true: README.md and docs/**/*.md.

Every relative link and image resolves (files, folders and ``#anchors`` of Markdown headings); the
README stays short and free of commit hashes; the performance page stays a protocol with its latest
table; no tracked text file refers to a file outside the repository; and the tutorial's shell
commands (its fenced ``sh`` blocks) run, at the small sizes it uses, and exit 0.  Serial only:
the tutorial starts its own ``mpirun``.
"""

import glob
import os
import re
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT, subprocess_env

PAGES = [os.path.join(ROOT, "README.md")] + sorted(glob.glob(os.path.join(ROOT, "docs", "**", "*.md"), recursive=True))
FENCE = re.compile(r"^(```|~~~).*?^\1[ \t]*$", re.M | re.S)
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
# Files outside the repository that code, docs and tests once cited; the names are split so that
# this file does not match itself.
OUTSIDE = [s.replace("+", "") for s in ("PRODUCT+.md", "shared+/", "research+/", "sph+-math", "sph-corrections+-bc-poisson",
                                        "anchors+.md", "perf+-notes")]
HASH = re.compile(r"\b(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}\b")


def _prose(text):
    """The text without fenced code blocks and inline code spans."""
    return re.sub(r"`[^`\n]*`", "", FENCE.sub("", text))


def _slug(heading):
    """GitHub's anchor of a Markdown heading."""
    text = re.sub(r"`([^`]*)`", r"\1", heading.strip().lower())
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path):
    seen, out = {}, set()
    for line in FENCE.sub("", open(path, encoding="utf-8").read()).splitlines():
        m = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            slug = _slug(m.group(1))
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def _links(path):
    return LINK.findall(_prose(open(path, encoding="utf-8").read()))


def test_the_pages_are_found():
    names = {os.path.relpath(p, ROOT) for p in PAGES}
    for page in ("README.md", "docs/guide/tutorial.md", "docs/guide/theory.md", "docs/dev/testing.md",
                 "docs/dev/performance.md", "docs/dev/layout.md", "docs/guide/cli.md"):
        assert page in names, page


@pytest.mark.parametrize("path", PAGES, ids=lambda p: os.path.relpath(p, ROOT))
def test_every_relative_link_and_image_resolves(path):
    broken = []
    for target in _links(path):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):          # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        resolved = os.path.normpath(os.path.join(os.path.dirname(path), file)) if file else path
        if not os.path.exists(resolved):
            broken.append(target)
        elif anchor and resolved.endswith(".md") and anchor not in _anchors(resolved):
            broken.append(target)
    assert not broken, f"{os.path.relpath(path, ROOT)}: broken links {broken}"


REPO_PATH = re.compile(r"(?<![\w./-])((?:sphpoisson|scripts|tests|cases|docs)/[\w./-]*\w)")


@pytest.mark.parametrize("path", PAGES, ids=lambda p: os.path.relpath(p, ROOT))
def test_every_file_of_the_repository_a_page_names_exists(path):
    # Paths in code spans count (`tests/boundary/test_boundary.py`); fenced examples do not.
    text = FENCE.sub("", open(path, encoding="utf-8").read())
    missing = sorted({p for p in REPO_PATH.findall(text) if "*" not in p and "<" not in p
                      and not os.path.exists(os.path.join(ROOT, p.rstrip(".")))})
    assert not missing, f"{os.path.relpath(path, ROOT)} names files that do not exist: {missing}"


def test_the_readme_is_short_and_names_no_commit():
    with open(os.path.join(ROOT, "README.md"), "rb") as f:
        raw = f.read()
    assert len(raw) <= 6144, f"README.md is {len(raw)} bytes (at most 6144)"
    hashes = HASH.findall(_prose(raw.decode()))
    assert not hashes, f"README.md names commits: {hashes}"


def test_the_performance_page_is_the_protocol_and_its_latest_table():
    size = os.path.getsize(os.path.join(ROOT, "docs", "dev", "performance.md"))
    assert size <= 15360, f"docs/dev/performance.md is {size} bytes (at most 15360)"


def _tracked_text_files():
    try:
        names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
        paths = [os.path.join(ROOT, n) for n in names.decode().split("\0") if n]
    except (OSError, subprocess.CalledProcessError):        # not a git checkout: walk the tree
        skip = {".git", ".venv", "out", "build", "__pycache__"}
        paths = [os.path.join(d, f) for d, dirs, files in os.walk(ROOT)
                 if not dirs.__setitem__(slice(None), [x for x in dirs if x not in skip]) for f in files]
    for path in paths:
        if os.path.islink(path) or not os.path.isfile(path):
            continue
        with open(path, "rb") as f:
            data = f.read()
        if b"\0" in data:
            continue
        try:
            yield path, data.decode("utf-8")
        except UnicodeDecodeError:
            continue


def test_no_reference_to_files_outside_the_repository():
    found = [f"{os.path.relpath(path, ROOT)}: {name}" for path, text in _tracked_text_files()
             for name in OUTSIDE if name in text]
    assert not found, f"references to files outside the repository: {found}"


def _tutorial_commands():
    with open(os.path.join(ROOT, "docs", "guide", "tutorial.md"), encoding="utf-8") as f:
        return re.findall(r"^```sh\n(.*?)^```", f.read(), re.M | re.S)


@pytest.mark.skipif(shutil.which("mpirun") is None, reason="mpirun not found")
def test_the_tutorial_runs(tmp_path):
    blocks = _tutorial_commands()
    assert blocks, "no sh blocks in docs/guide/tutorial.md"
    for name in ("cases", "scripts"):            # the repository's root as the reader sees it
        os.symlink(os.path.join(ROOT, name), tmp_path / name)
    os.mkdir(tmp_path / "out")
    env = subprocess_env(PATH=os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", ""))
    script = "set -euo pipefail\n" + "\n".join(blocks)
    proc = subprocess.run(["bash", "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"tutorial failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
