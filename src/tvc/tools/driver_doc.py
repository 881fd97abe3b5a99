"""The state table of docs/driver.md, rendered from ``tvc.control.modes.TABLE``.
``python -m tvc.tools.driver_doc docs/driver.md`` rewrites the part between the markers; a test checks that the
file is up to date."""

from __future__ import annotations

import sys
from pathlib import Path

from tvc.control.modes import BEGIN, END, markdown


def update(path: Path) -> bool:
    """Rewrite the generated part of ``path``; True when it changed."""
    text = path.read_text()
    start, end = text.index(BEGIN), text.index(END) + len(END)
    new = text[:start] + markdown() + text[end:]
    if new != text:
        path.write_text(new)
    return new != text


if __name__ == "__main__":
    update(Path(sys.argv[1]))
