"""The README's shell blocks that a user runs after `make run` (tests/test_e2e.py runs them as typed)."""

from __future__ import annotations

import re

_NOT_RUN = re.compile(r"<!-- not run by tests/test_e2e\.py: (.+?) -->")


def readme_blocks(text: str) -> list[tuple[int, str]]:
    """``(line, code)`` of the README's ``bash`` blocks, in order, except those after a ``not run`` marker (which
    must give its reason): the commands a user types after ``make run``."""
    blocks, pending, lines = [], None, text.splitlines()
    i = 0
    while i < len(lines):
        m = _NOT_RUN.search(lines[i])
        if m:
            pending = m.group(1)
        elif lines[i].startswith("```"):
            lang, start = lines[i][3:].strip(), i
            i += 1
            body = []
            while not lines[i].startswith("```"):
                body.append(lines[i])
                i += 1
            if lang == "bash" and pending is None:
                blocks.append((start + 1, "\n".join(body)))
            pending = None
        i += 1
    return blocks
