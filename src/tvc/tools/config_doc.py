"""What the configuration's declarations (``tvc.config``) say, written out: the reference in
docs/configuration.md, the MAVLink parameter table in docs/mavlink.md and the commented defaults in
config/tvc.toml. ``python -m tvc.tools.config_doc [ROOT]`` rewrites the three (the docs between their markers,
the TOML file whole); a test checks that they are up to date."""

from __future__ import annotations

import json
import re
import sys
import textwrap
from pathlib import Path

from tvc.config import Setting, sections, settings
from tvc.control.params import PARAMS

BEGIN = "<!-- generated from the declarations in tvc.config by `python -m tvc.tools.config_doc`: do not edit -->"
END = "<!-- end of the generated part -->"
PARAM_BEGIN = "<!-- generated from tvc.control.params and tvc.config by `python -m tvc.tools.config_doc`: do not edit -->"
_PARAM_OF = {p.config_key: p.name for p in PARAMS}
_COMMENT_AT = 32  # the column of the TOML file's comments
_WIDTH = 120


def toml_value(value: object) -> str:
    """``value`` (plain data: a number, a string, a bool, a list) written as TOML."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML for {value!r}")


def _plain_text(markdown: str) -> str:
    return re.sub(r"\[([^\]]+)\]\([^)]+\)", r"\1", markdown)


def _bounds(s: Setting) -> str:
    """The allowed values as a comment states them: ``[1.0, 2000.0] mm``, ``"hold" or "disable"``."""
    if s.choices:
        quoted = [json.dumps(c) for c in s.choices]
        return ", ".join(quoted[:-1]) + " or " + quoted[-1]
    if s.lo is None:
        return ""
    rng = s.allowed[s.allowed.index("[") :]
    return ("each " if s.type.startswith("list") else "") + rng


def _comment_lines(first: str, text: str, bounds: str) -> list[str]:
    """``first`` with the comment aligned after it, wrapped; the allowed values are not split."""
    pad = max(_COMMENT_AT - 1, len(first) + 2)
    comment = "; ".join(part for part in (text, bounds.replace(" ", "\u00a0")) if part)
    lines = [line.replace("\u00a0", " ") for line in textwrap.wrap(comment, _WIDTH - pad - 2, break_on_hyphens=False)]
    out = [f"{first:<{pad}} # {lines[0]}"]
    out += [f"{'':<{pad}} # {line}" for line in lines[1:]]
    return out


def default_toml() -> str:
    """config/tvc.toml: every key with its default, its meaning and its allowed values."""
    out = [
        "# tvc's defaults: the paper's thruster (Table 1 and Table 2) on loopback endpoints. Generated from the",
        "# declarations in src/tvc/config.py by `python -m tvc.tools.config_doc`: do not edit (a test compares).",
        "# A vehicle's file (tvc run --config FILE) states only what differs; its real CAN channel, MAVLink and Zenoh",
        "# addresses belong there. Units are in the key names; each comment ends with the allowed values.",
        "# `tvc check-config FILE` validates a file and prints the effective values.",
    ]
    by_section: dict[str, list[Setting]] = {}
    for s in settings():
        by_section.setdefault(s.key.rpartition(".")[0], []).append(s)
    for sec in sections():
        out += ["", *(f"# {line}" for line in textwrap.wrap(_plain_text(sec.doc), _WIDTH - 2)), f"[{sec.key}]"]
        for s in by_section.get(sec.key, []):
            name = s.key.rpartition(".")[2]
            if isinstance(s.default, list) and s.default and isinstance(s.default[0], list):
                out += _comment_lines(f"{name} = [", s.description, _bounds(s))
                out += [f"  {toml_value(row)}," for row in s.default] + ["]"]
            else:
                out += _comment_lines(f"{name} = {toml_value(s.default)}", s.description, _bounds(s))
    return "\n".join(out) + "\n"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _default_cell(s: Setting) -> str:
    if isinstance(s.default, list) and s.default and isinstance(s.default[0], list):
        return f"{len(s.default)} × {len(s.default[0])} table (config/tvc.toml)"
    return f"`{toml_value(s.default)}`"


def reference_markdown() -> str:
    """The reference of docs/configuration.md, between its markers."""
    out = [BEGIN]
    by_section: dict[str, list[Setting]] = {}
    for s in settings():
        by_section.setdefault(s.key.rpartition(".")[0], []).append(s)
    for sec in sections():
        out += ["", f"#### `[{sec.key}]`", "", sec.doc, "", "| key | default | allowed | meaning |", "|---|---|---|---|"]
        for s in by_section.get(sec.key, []):
            name = s.key.rpartition(".")[2]
            meaning = s.description + (f" (MAVLink parameter `{_PARAM_OF[s.key]}`)" if s.key in _PARAM_OF else "")
            out.append(f"| `{name}` | {_default_cell(s)} | {_cell(s.allowed)} | {_cell(meaning)} |")
    return "\n".join([*out, "", END])


def params_markdown() -> str:
    """The parameter table of docs/mavlink.md, between its markers."""
    out = [PARAM_BEGIN, "", "| name | config key | default | range | what |", "|---|---|---|---|---|"]
    for p in PARAMS:
        unit = f" {p.unit}" if p.unit else ""
        out.append(f"| {p.name} | `{p.config_key}` | {p.default:g}{unit} | {p.lo:g}-{p.hi:g}{unit} | {_cell(p.description)} |")
    return "\n".join([*out, "", END])


def _between(text: str, begin: str, body: str) -> str:
    start = text.index(begin)
    end = text.index(END, start) + len(END)
    return text[:start] + body + text[end:]


def generated(root: Path) -> dict[Path, str]:
    """What each generated file under ``root`` should hold."""
    conf, mav = root / "docs" / "configuration.md", root / "docs" / "mavlink.md"
    return {
        conf: _between(conf.read_text(), BEGIN, reference_markdown()),
        mav: _between(mav.read_text(), PARAM_BEGIN, params_markdown()),
        root / "config" / "tvc.toml": default_toml(),
    }


def update(root: Path) -> list[Path]:
    """Rewrite the generated files under ``root``; the ones that changed."""
    changed = []
    for path, text in generated(root).items():
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
            changed.append(path)
    return changed


if __name__ == "__main__":
    for path in update(Path(sys.argv[1]) if len(sys.argv) > 1 else Path.cwd()):
        print(f"rewrote {path}")
