"""Reading a case file: TOML parsing, ``--set`` overrides, file paths anchored at the case file."""

import os
import re
import tomllib

from ..errors import CaseError


def read_toml(path):
    """Parse a case file; raise CaseError for a missing file or a TOML syntax error."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise CaseError(f"{path}: no such case file") from None
    except IsADirectoryError:
        raise CaseError(f"{path}: is a directory, not a case file") from None
    except tomllib.TOMLDecodeError as exc:
        raise CaseError(f"{path}: invalid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise CaseError(f"{path}: not a UTF-8 text file") from None


_BARE_WORD = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def parse_override(item):
    """Split ``KEY=VALUE`` (VALUE in TOML syntax) into ``(dotted_key, value)``."""
    key, sep, text = item.partition("=")
    key = key.strip()
    if not sep or not key:
        raise CaseError(f"--set {item}: expected KEY=VALUE, e.g. --set sph.h_over_dx=1.5")
    if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$", key):
        raise CaseError(f"--set {item}: {key!r} is not a dotted key such as sph.kernel")
    text = text.strip()
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if _BARE_WORD.match(text):
            value = text
        else:
            raise CaseError(f"--set {key}: {text!r} is not a TOML value "
                            f"(strings need quotes: --set {key}='\"{text}\"')") from None
    return key, value


def apply_overrides(raw, overrides):
    """Return a copy of the raw case table with the dotted ``(key, value)`` overrides applied."""
    import copy
    raw = copy.deepcopy(raw)
    for key, value in overrides:
        node = raw
        parts = key.split(".")
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise CaseError(f"--set {key}: {p!r} is a value, not a table")
            node = nxt
        node[parts[-1]] = value
    return raw


def anchor_paths(raw, directory):
    """A copy of the raw case table with its relative file paths made relative to ``directory``
    (the case file's).  Not collective."""
    import copy
    raw = copy.deepcopy(raw)
    for table in ("domain", "particles"):          # domain.file (a mesh), particles.file (a scene)
        t = raw.get(table)
        if isinstance(t, dict) and isinstance(t.get("file"), str) and t["file"].strip():
            t["file"] = os.path.join(directory, os.path.expanduser(t["file"]))
    return raw
